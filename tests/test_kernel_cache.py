"""The compiled kernels' cache folder follows the sources: a change to any kernel's source, or to a module whose
constants a kernel freezes, compiles afresh (numba alone would keep a caller's stale copy of a changed callee)."""

from __future__ import annotations

import shutil

import numba

from service.core import kernel_cache


def _tree(tmp_path):
    service = tmp_path / "service"
    for folder in kernel_cache.SOURCES:
        shutil.copytree(kernel_cache.SERVICE / folder, service / folder,
                        ignore=shutil.ignore_patterns("__pycache__"))
    return service


def test_the_folder_is_named_by_every_source_a_kernel_compiles_from(tmp_path, monkeypatch):
    monkeypatch.setattr(kernel_cache, "SERVICE", _tree(tmp_path))
    first = kernel_cache.sources_hash()
    assert first == kernel_cache.sources_hash()  # a function of the sources alone
    layout = tmp_path / "service" / "core" / "kernels" / "layout.py"  # constants only: no kernel in it
    layout.write_text(layout.read_text().replace("P_STEP = ", "P_STEP =  "))
    assert kernel_cache.sources_hash() != first


def test_a_given_cache_dir_holds_one_folder_per_version_and_the_tree_keeps_only_its_own(tmp_path, monkeypatch):
    service = _tree(tmp_path)
    monkeypatch.setattr(kernel_cache, "SERVICE", service)
    previous = numba.config.CACHE_DIR
    try:
        monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "given"))
        assert kernel_cache.configure() == tmp_path / "given" / kernel_cache.sources_hash()
        assert numba.config.CACHE_DIR == str(tmp_path / "given" / kernel_cache.sources_hash())
        monkeypatch.delenv("NUMBA_CACHE_DIR")
        former = service / "__pycache__" / "kernels" / "0123456789abcdef"
        former.mkdir(parents=True)
        folder = kernel_cache.configure()
        assert folder == service / "__pycache__" / "kernels" / kernel_cache.sources_hash()
        assert not former.exists()  # the source tree's kernels of former sources go
    finally:
        numba.config.CACHE_DIR = previous
