"""`mambavo selfcheck`: a quick end-to-end check of an installation.

It exercises the Rust extension and the torch geometry on the same random inputs and checks
the analytic projection Jacobians against finite differences, so a broken build, a missing
dependency or a platform numerics problem shows up in seconds.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np


@dataclass
class CheckResult:
    name: str
    error: float
    tolerance: float

    @property
    def passed(self) -> bool:
        return bool(np.isfinite(self.error) and self.error <= self.tolerance)


def _random_tangents(rng: np.random.Generator, n: int, dim: int) -> np.ndarray:
    x = rng.normal(size=(n, dim))
    angles = rng.choice([0.0, 1e-9, 1e-4, 0.5, 2.0, np.pi - 1e-6], size=n)
    phi = x[:, 3:6] / np.linalg.norm(x[:, 3:6], axis=1, keepdims=True)
    x[:, 3:6] = phi * angles[:, None]
    return x


def run_checks(seed: int = 0, n: int = 256) -> list[CheckResult]:
    """Runs the checks and returns one result per check (never raises on a mismatch)."""
    import torch

    from mambavo import _core as core
    from mambavo import geometry as geo

    rng = np.random.default_rng(seed)
    results = []

    def compare(name, rust_out, torch_out, tol):
        err = float(np.max(np.abs(np.asarray(rust_out) - torch_out.detach().numpy())))
        results.append(CheckResult(name, err, tol))

    xi = _random_tangents(rng, n, 6)
    zeta = np.concatenate([_random_tangents(rng, n, 6), rng.normal(size=(n, 1))], axis=1)
    compare("se3 exp (rust vs torch)", core.se3_exp(xi), geo.se3_exp(torch.from_numpy(xi)), 1e-12)
    compare("se3 log (rust vs torch)", core.se3_log(core.se3_exp(xi)),
            geo.se3_log(torch.from_numpy(core.se3_exp(xi))), 1e-10)
    compare("sim3 exp (rust vs torch)", core.sim3_exp(zeta) / np.abs(core.sim3_exp(zeta)).max(1, keepdims=True),
            geo.sim3_exp(torch.from_numpy(zeta)) / torch.from_numpy(np.abs(core.sim3_exp(zeta)).max(1, keepdims=True)), 1e-12)
    compare("se3 left Jacobian (rust vs torch)", core.se3_left_jacobian(xi),
            geo.se3_left_jacobian(torch.from_numpy(xi)), 1e-11)

    pose = core.se3_exp(rng.normal(scale=0.2, size=(n, 6)))
    k = np.array([320.0, 320.0, 320.0, 240.0])
    pts = np.concatenate([rng.normal(size=(n, 2)), rng.uniform(2, 6, size=(n, 1))], axis=1)
    pix, _, j_pose, _ = core.project_points(pose, k, pts)
    h = 1e-6
    fd = np.zeros_like(j_pose)
    for a in range(6):
        d = np.zeros(6)
        d[a] = h
        plus = core.project_points(core.se3_compose(core.se3_exp(d), pose), k, pts)[0]
        minus = core.project_points(core.se3_compose(core.se3_exp(-d), pose), k, pts)[0]
        fd[:, :, a] = (plus - minus) / (2 * h)
    results.append(CheckResult("projection Jacobian vs finite differences",
                               float(np.max(np.abs(fd - j_pose))), 1e-4))
    results.append(CheckResult("projection finite", 0.0 if np.isfinite(pix).all() else np.inf, 0.0))
    return results


def main(seed: int = 0) -> int:
    from mambavo import __version__
    from mambavo import _core as core

    start = time.perf_counter()
    results = run_checks(seed)
    width = max(len(r.name) for r in results)
    print(f"mambavo {__version__} (core {core.__version__}) self-check")
    for r in results:
        status = "ok  " if r.passed else "FAIL"
        print(f"  {status} {r.name:<{width}}  max error {r.error:.2e} (tolerance {r.tolerance:.0e})")
    failed = [r for r in results if not r.passed]
    print(f"{len(results) - len(failed)} passed, {len(failed)} failed "
          f"in {time.perf_counter() - start:.2f} s")
    return 1 if failed else 0
