"""The actor run through onnxruntime's C API, callable from a compiled loop: no Python between two steps.

The Python binding's ``run_with_iobinding`` costs about 4.5 µs a call for the shipped actor, most of it the
binding's own work (argument conversion, the GIL, result objects) around onnxruntime's ``Run``. The same
``Run``, called from a numba kernel through the C API's function table, costs about 2.8 µs, and the policy
loop (:mod:`service.solvers.fused`) then runs every step in one kernel call.

What runs the actor is still onnxruntime: the ``libonnxruntime`` that the ``onnxruntime`` wheel ships beside
its Python binding (the same version, the same kernels), through its stable C ABI (``OrtApi``, a table of
function pointers whose order never changes between versions). The session is made with the Python session's
options (one intra-op and one inter-op thread, sequential), so its outputs are the binding's bit for bit
(``tests/test_fused_native.py``). Its input and output are tensors over the loop's own ``obs`` and ``action``
arrays: ``Run`` reads the one and writes the other in place, nothing is allocated per call.

:func:`native_library` is ``None`` where the wheel has no such library (the loop then calls the binding).
"""

from __future__ import annotations

import ctypes
import functools
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

ORT_API_VERSION = 13  # the oldest table that has every function used here (onnxruntime 1.13)
P = ctypes.c_void_p

# Indices into OrtApi (onnxruntime_c_api.h, ``struct OrtApi``: append-only, so stable across versions).
_GET_ERROR_MESSAGE = 2
_CREATE_ENV = 3
_CREATE_SESSION_FROM_ARRAY = 8
_RUN = 9
_CREATE_SESSION_OPTIONS = 10
_SET_SESSION_EXECUTION_MODE = 13
_SET_INTRA_OP_NUM_THREADS = 24
_SET_INTER_OP_NUM_THREADS = 25
_SESSION_GET_INPUT_COUNT = 30
_SESSION_GET_OUTPUT_COUNT = 31
_CREATE_TENSOR_WITH_DATA_AS_ORT_VALUE = 49
_CREATE_CPU_MEMORY_INFO = 69
_RELEASE_STATUS = 93
_RELEASE_MEMORY_INFO = 94
_RELEASE_SESSION = 95
_RELEASE_VALUE = 96
_RELEASE_SESSION_OPTIONS = 100
_TABLE_SIZE = 101

_ORT_LOGGING_LEVEL_ERROR = 3
_ORT_SEQUENTIAL = 0
_ORT_ARENA_ALLOCATOR, _ORT_MEM_TYPE_DEFAULT = 1, 0
_ONNX_FLOAT = 1

# H_*: the int64 handles a kernel passes to :func:`ort_run`.
H_RUN, H_SESSION, H_INPUT_NAMES, H_INPUTS, H_OUTPUT_NAMES, H_OUTPUTS = range(6)
H_SIZE = 6


class NativeError(RuntimeError):
    """onnxruntime's C API refused a call (its message)."""


class _ApiBase(ctypes.Structure):
    _fields_ = [("GetApi", ctypes.CFUNCTYPE(P, ctypes.c_uint32)),
                ("GetVersionString", ctypes.CFUNCTYPE(ctypes.c_char_p))]


@dataclass(frozen=True)
class NativeLibrary:
    """The C API of the ``libonnxruntime`` beside the Python binding.

    :ivar path: the library file. :ivar version: what it says it is (``1.32.0``).
    :ivar table: the ``OrtApi`` function pointers (addresses). :ivar env: the process's ``OrtEnv``.
    """

    path: Path
    version: str
    table: tuple[int, ...]
    env: int

    def function(self, index: int, *argtypes: Any, restype: Any = P) -> Callable[..., Any]:
        return ctypes.CFUNCTYPE(restype, *argtypes)(self.table[index])

    def check(self, status: int | None) -> None:
        """Raise the status's message (and release it) when a call failed."""
        if status:
            message = self.function(_GET_ERROR_MESSAGE, P, restype=ctypes.c_char_p)(status)
            self.function(_RELEASE_STATUS, P, restype=None)(status)
            raise NativeError(f"onnxruntime ({self.version}, C API): {message.decode(errors='replace')}")


@functools.cache
def native_library() -> NativeLibrary | None:
    """The C API of the installed onnxruntime (loaded once per process), or ``None`` where the wheel ships no
    ``libonnxruntime``, it does not load, or its version differs from the binding's (the loop then calls the
    binding)."""
    import onnxruntime

    folder = Path(onnxruntime.__file__).parent / "capi"
    candidates = sorted(folder.glob("libonnxruntime.so*")) + sorted(folder.glob("libonnxruntime.*dylib"))
    if not candidates:
        return None
    try:
        lib = ctypes.CDLL(str(candidates[0]))
        get_api_base = lib.OrtGetApiBase
    except (OSError, AttributeError):  # another platform's build, a broken install: the binding still works
        return None
    get_api_base.restype = P
    base = _ApiBase.from_address(get_api_base())
    version = base.GetVersionString().decode()
    if version != onnxruntime.__version__.split("+")[0]:
        return None
    api = base.GetApi(ORT_API_VERSION)
    if not api:
        return None
    table = tuple(int(a or 0) for a in (P * _TABLE_SIZE).from_address(api))
    partial = NativeLibrary(candidates[0], version, table, 0)
    env = P()
    partial.check(partial.function(_CREATE_ENV, ctypes.c_int, ctypes.c_char_p, ctypes.POINTER(P))(
        _ORT_LOGGING_LEVEL_ERROR, b"endo-ik", ctypes.byref(env)))
    return NativeLibrary(candidates[0], version, table, int(env.value or 0))


class NativeSession:
    """An onnxruntime session over one model whose input is ``obs`` and whose output is ``action``.

    :param model: the ONNX model's bytes (one input, one output, both float32).
    :param obs: ``(1, D)`` float32, C-contiguous: what every run reads (the caller writes it in place).
    :param action: ``(1, A)`` float32, C-contiguous: what every run writes.
    :ivar handles: ``(H_SIZE,)`` int64, what a kernel passes to :func:`ort_run`.

    The arrays must live as long as the session (it holds them). Not for concurrent use.
    """

    def __init__(self, library: NativeLibrary, model: bytes, input_name: str, output_name: str,
                 obs: np.ndarray, action: np.ndarray) -> None:
        for name, a in (("obs", obs), ("action", action)):
            if a.dtype != np.float32 or not a.flags.c_contiguous or a.ndim != 2:
                raise ValueError(f"{name}: expected a C-contiguous 2-D float32 array, got {a.dtype} {a.shape}")
        self.library, self.obs, self.action = library, obs, action
        self._owned: list[tuple[Callable[..., Any], int]] = []  # (its release function, handle), released in reverse
        f, check = library.function, library.check
        try:
            options = P()
            check(f(_CREATE_SESSION_OPTIONS, ctypes.POINTER(P))(ctypes.byref(options)))
            self._owned.append((self._release(_RELEASE_SESSION_OPTIONS), int(options.value or 0)))
            check(f(_SET_INTRA_OP_NUM_THREADS, P, ctypes.c_int)(options, 1))
            check(f(_SET_INTER_OP_NUM_THREADS, P, ctypes.c_int)(options, 1))
            check(f(_SET_SESSION_EXECUTION_MODE, P, ctypes.c_int)(options, _ORT_SEQUENTIAL))
            session = P()
            check(f(_CREATE_SESSION_FROM_ARRAY, P, ctypes.c_char_p, ctypes.c_size_t, P, ctypes.POINTER(P))(
                library.env, model, len(model), options, ctypes.byref(session)))
            self._owned.append((self._release(_RELEASE_SESSION), int(session.value or 0)))
            for index, what in ((_SESSION_GET_INPUT_COUNT, "inputs"), (_SESSION_GET_OUTPUT_COUNT, "outputs")):
                n = ctypes.c_size_t()
                check(f(index, P, ctypes.POINTER(ctypes.c_size_t))(session, ctypes.byref(n)))
                if n.value != 1:
                    raise NativeError(f"the model has {n.value} {what}, expected 1")
            memory = P()
            check(f(_CREATE_CPU_MEMORY_INFO, ctypes.c_int, ctypes.c_int, ctypes.POINTER(P))(
                _ORT_ARENA_ALLOCATOR, _ORT_MEM_TYPE_DEFAULT, ctypes.byref(memory)))
            self._owned.append((self._release(_RELEASE_MEMORY_INFO), int(memory.value or 0)))
            values = [self._tensor(memory, a) for a in (obs, action)]
        except BaseException:
            self.close()
            raise
        # The name and value arrays the C API reads at every run: kept alive by self.
        self._input_names = (ctypes.c_char_p * 1)(input_name.encode())
        self._output_names = (ctypes.c_char_p * 1)(output_name.encode())
        self._inputs, self._outputs = (P * 1)(values[0]), (P * 1)(values[1])
        self.handles = np.array([library.table[_RUN], session.value, ctypes.addressof(self._input_names),
                                 ctypes.addressof(self._inputs), ctypes.addressof(self._output_names),
                                 ctypes.addressof(self._outputs)], dtype=np.int64)

    def _release(self, index: int) -> Callable[..., Any]:
        return self.library.function(index, P, restype=None)

    def _tensor(self, memory: ctypes.c_void_p, a: np.ndarray) -> int:
        shape = (ctypes.c_int64 * a.ndim)(*a.shape)
        value = P()
        self.library.check(self.library.function(
            _CREATE_TENSOR_WITH_DATA_AS_ORT_VALUE, P, P, ctypes.c_size_t, ctypes.POINTER(ctypes.c_int64),
            ctypes.c_size_t, ctypes.c_int, ctypes.POINTER(P))(
            memory, a.ctypes.data, a.nbytes, shape, a.ndim, _ONNX_FLOAT, ctypes.byref(value)))
        self._owned.append((self._release(_RELEASE_VALUE), int(value.value or 0)))
        return int(value.value or 0)

    def run(self) -> None:
        """One run from Python (``obs`` → ``action``), as a kernel does it."""
        self.library.check(ort_run(self.handles, self.obs, self.action))

    def close(self) -> None:
        """Release what the C API made (idempotent)."""
        self.handles = np.zeros(H_SIZE, dtype=np.int64)
        while self._owned:
            release, handle = self._owned.pop()
            release(handle)

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # at interpreter exit the modules it needs may be gone; the process frees it all anyway
            pass


@intrinsic
def _call_run(typingctx, run, session, input_names, inputs, output_names, outputs, obs, action):
    """``OrtApi::Run(session, NULL, input_names, inputs, 1, output_names, 1, outputs)`` through the function
    pointer ``run`` (an address, so that a cached kernel holds no address of this process); returns the
    ``OrtStatus*`` as an integer, 0 on success.

    ``obs`` and ``action`` are the arrays the session's tensors lie over: the call reads the one and writes the
    other through pointers the compiler cannot see, so a barrier on each side of it takes their data pointers
    and clobbers memory. Without it the compiler may keep the kernel's writes to ``obs`` past the call and its
    reads of ``action`` before it (it does, once the loop's kernels are inlined into one function: the run
    then reads the previous step's observation)."""
    signature = types.int64(types.int64, types.int64, types.int64, types.int64, types.int64, types.int64, obs,
                            action)

    def codegen(context, builder, sig, args):
        i64, ptr = ir.IntType(64), ir.IntType(8).as_pointer()
        data = [builder.bitcast(context.make_array(sig.args[i])(context, builder, args[i]).data, ptr) for i in (6, 7)]
        barrier = ir.FunctionType(ir.VoidType(), [ptr, ptr])
        builder.asm(barrier, "", "r,r,~{memory}", data, side_effect=True)
        fn_type = ir.FunctionType(ptr, [ptr, ptr, ptr, ptr, i64, ptr, i64, ptr])
        fn = builder.inttoptr(args[0], fn_type.as_pointer())
        p = [builder.inttoptr(a, ptr) for a in args[1:6]]
        one = ir.Constant(i64, 1)
        status = builder.call(fn, [p[0], ir.Constant(ptr, None), p[1], p[2], one, p[3], one, p[4]])
        builder.asm(barrier, "", "r,r,~{memory}", data, side_effect=True)
        return builder.ptrtoint(status, i64)

    return signature, codegen


@njit(cache=True)
def ort_run(handles: np.ndarray, obs: np.ndarray, action: np.ndarray) -> int:
    """Run the session ``handles`` names (:attr:`NativeSession.handles`), whose tensors lie over ``obs`` and
    ``action``; the ``OrtStatus*``, 0 on success."""
    return _call_run(handles[H_RUN], handles[H_SESSION], handles[H_INPUT_NAMES],  # type: ignore[call-arg]
                     handles[H_INPUTS], handles[H_OUTPUT_NAMES], handles[H_OUTPUTS], obs, action)


@njit(cache=True)
def ort_run_many(handles: np.ndarray, obs: np.ndarray, action: np.ndarray, n: int) -> int:
    """``n`` runs in a row, as a kernel makes them (for timing a run: ``endo-ik bench``); the first failure's
    ``OrtStatus*``, or 0."""
    for _ in range(n):
        status = ort_run(handles, obs, action)
        if status != 0:
            return status
    return 0
