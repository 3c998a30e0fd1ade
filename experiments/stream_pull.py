"""Does a null-space pull keep a ``nearest`` stream off the branch that ends? The 1 kHz streams of
``experiments/prefer_eval.py`` on the held-out chains where ``nearest`` jumps (seeds 2002 and 2003, 7 joints, rolling
bends), each answer then moved along the goal's null space toward a larger manipulability and away from the limits.

    .venv/bin/python experiments/stream_pull.py [--c 0 1 3] [--most 0.001 0.003] [--seeds 2002 2003]

The pull, after each reached answer: the gradient (by differences) of ``H(q) = Σ log σᵢ`` (the singular values of
the goal's range-scaled Jacobian, the orientation's rows weighed as the finish weighs them) ``+ Σ log(uⱼ·vⱼ)`` (each
joint's distance to either limit, a share of its range), projected on the null space, a step of ``min(c · m, most)``
of a range along it (``m``: the request's own largest joint move, so a held target is not moved), then the
least-motion steps back to the goal (:func:`service.core.kernels.goals.approach`); kept where they reach it.
Printed per chain and setting: the largest jump against the path's step, the samples over 5×, the sample of the
largest jump, how far the pull moved in all, and the answers' distance to the path's own configuration.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
from prefer_eval import SHARED, TOL, chains  # this folder's (the script's own on sys.path)
from shared_eval import training_pool_keys

from service.core.kernels import goals as kernel
from service.core.kernels.kinematics import fk_frames, jacobian
from service.core.kernels.layout import chain_array
from service.core.kinematics import Instrument
from service.solvers.policy import PolicySolver
from service.tools.stream import smooth_path

STOP_MM, STOP_RAD = TOL.position_mm, math.radians(TOL.orientation_deg)


def merit(q: np.ndarray, chain: np.ndarray, scale: np.ndarray, lower: np.ndarray, upper: np.ndarray
          ) -> tuple[float, np.ndarray]:
    """``H(q)`` and the goal's range-scaled Jacobian rows at ``q``."""
    e, tip, frames, _, _ = kernel._work(q, chain)
    fk_frames(q, chain, tip, frames)
    A, r = np.empty((6, q.shape[0])), np.empty(6)
    kernel._goal_rows(jacobian(q, tip, frames, chain), e, 6, scale, STOP_MM, STOP_RAD, A, r)
    h = float(np.sum(np.log(np.linalg.svd(A, compute_uv=False))))
    u, v = np.maximum((q - lower) / scale, 1e-12), np.maximum((upper - q) / scale, 1e-12)
    return h + float(np.sum(np.log(u) + np.log(v))), A


def pulled(q: np.ndarray, before: np.ndarray, target: np.ndarray, inst: Instrument, chain: np.ndarray, c: float,
           most: float) -> tuple[np.ndarray, float]:
    """``q`` moved along the goal's null space toward a larger ``H`` and back to the goal; the move (a share of a
    range; 0 where it was not kept)."""
    lower, upper = inst.lower, inst.upper
    scale = upper - lower
    size = min(c * float(np.max(np.abs(q - before) / scale)), most)
    if size <= 0.0:
        return q, 0.0
    h0, A = merit(q, chain, scale, lower, upper)
    gradient = np.empty(q.shape[0])
    for j in range(q.shape[0]):
        qp = q.copy()
        qp[j] += 1e-6 * scale[j]
        gradient[j] = (merit(qp, chain, scale, lower, upper)[0] - h0) / 1e-6
    null = np.linalg.svd(A)[2][6:].T
    direction = null @ (null.T @ gradient)
    if not np.all(np.isfinite(direction)) or not np.any(direction):
        return q, 0.0
    trial = np.clip(q + size * direction / np.max(np.abs(direction)) * scale, lower, upper)
    if kernel.approach(trial, np.ascontiguousarray(target), chain, 6, 1e-3, 12, STOP_MM, STOP_RAD, 0.01):
        return trial, float(np.max(np.abs(trial - q) / scale))
    return q, 0.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--c", type=float, nargs="*", default=[0.0, 1.0, 3.0])
    parser.add_argument("--most", type=float, nargs="*", default=[0.001, 0.003])
    parser.add_argument("--seeds", type=int, nargs="*", default=[2002, 2003])
    parser.add_argument("--samples", type=int, default=10000)
    args = parser.parse_args()
    pool_keys = training_pool_keys(SHARED)
    print("| seed | c | most | jump / path step, max | samples over 5× | at sample | pulled in all (ranges) | "
          "distance to the path's configuration at 1,000 / 5,000 / 9,000 |\n|---|---|---|---|---|---|---|---|")
    for seed in args.seeds:
        inst = next(i for kind, i in chains(seed, pool_keys) if kind == "7 joints, rolling bends")
        solver, chain = PolicySolver.load(SHARED, inst), chain_array(inst)
        scale = inst.upper - inst.lower
        path = smooth_path(inst, args.samples, 1000.0, seed)
        targets = inst.fk(path)
        step = np.max(np.abs(np.diff(path, axis=0)) / scale, axis=1)
        for c in args.c:
            for most in args.most if c > 0 else args.most[:1]:
                q, answers, moved = path[0].copy(), [path[0].copy()], 0.0
                for k in range(1, args.samples):
                    r = solver.solve(targets[k], q, TOL, prefer="nearest")
                    answer = np.array(r.q)
                    if r.status == "reached" and c > 0:
                        answer, m = pulled(answer, q, targets[k], inst, chain, c, most)
                        moved += m
                    q = answer
                    answers.append(q)
                got = np.array(answers)
                ratio = np.max(np.abs(np.diff(got, axis=0)) / scale, axis=1) / np.maximum(step, 1e-12)
                distance = np.max(np.abs(got - path) / scale, axis=1)
                print(f"| {seed} | {c:g} | {most:g} | {ratio.max():.1f} | {int(np.sum(ratio > 5))} | "
                      f"{int(np.argmax(ratio)) + 1} | {moved:.2f} | "
                      f"{' / '.join(f'{distance[i]:.3f}' for i in (1000, 5000, 9000) if i < len(distance))} |",
                      flush=True)


if __name__ == "__main__":
    main()
