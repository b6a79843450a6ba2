"""The stable model's slip law fitted on nominal vs domain-randomized data, judged on held-out
trajectories of randomized physics (issue 26: models trained on randomized data).

    pushjax generate --out results/rand_data --set data.randomize.friction_block_bumper=[0.3,0.8] \\
        --set data.randomize.friction_block_ground=[0.3,0.8] --set data.randomize.mass_scale=[0.5,2]
    python -m experiments.randomized_slip --data results/rand_data --out results/rand_slip

Fits, on the train split, (a) the nominal law (three coefficients, as ``pushjax train stable`` on
nominal data gives: the frictions ignored) and (b) the friction-dependent law (nine, given each
trajectory's drawn frictions), and (c) takes the glued block (no slip). On the held-out split it
reports the error of the predicted slide along the bumper, per control period and over windows of
``--window`` m driven (open loop from the window's start, in contact throughout), binned by the
trajectories' block-bumper and block-ground friction. Prints the table and writes ``slip.json``; with
``--save DIR`` writes the randomized fit as a model directory for ``--set run.model_dir=DIR``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from experiments import _common
from pushjax import data as data_lib
from pushjax.models import checkpoint
from pushjax.models.stable import StableConfig, StableModel, slip_regression, solve_slip
from pushjax.sim.scene import SceneConfig

BINS = (0.3, 0.45, 0.65, 0.81)  # friction bins of the drawn values (low, mid, high)


def held_out_rows(trajectory, reference) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(x (N, 9), y (N,), dist (N,))``: a trajectory's rows of :func:`slip_regression` and the
    distance (m) driven in each of those periods."""
    x, y = slip_regression([trajectory], reference)
    keep = np.asarray(trajectory.contact[:-1], bool) & np.asarray(trajectory.contact[1:], bool)
    return x, y, np.abs(np.asarray(trajectory.control)[keep, 0]) * trajectory.dt


def window_errors(pred: np.ndarray, y: np.ndarray, dist: np.ndarray, window: float) -> list[float]:
    """|predicted - observed| slide (m) at the end of each window of ``window`` m driven in contact."""
    out, acc, err_pred, err_obs = [], 0.0, 0.0, 0.0
    for d, p, o in zip(dist, pred, y):
        acc, err_pred, err_obs = acc + d, err_pred + p, err_obs + o
        if acc >= window:
            out.append(abs(err_pred - err_obs))
            acc, err_pred, err_obs = 0.0, 0.0, 0.0
    return out


def as_nine(coef: np.ndarray) -> np.ndarray:
    """A law's coefficients as the nine of the friction-dependent law (zeros for the missing terms)."""
    return np.concatenate([coef, np.zeros(9 - len(coef))])


def friction_bin(value: float) -> str:
    for lo, hi in zip(BINS[:-1], BINS[1:]):
        if lo <= value < hi:
            return f"{lo:g}-{hi:g}"
    return "other"


@_common.clean_errors("randomized_slip")
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, help="a dataset generated with data.randomize frictions")
    p.add_argument("--out", default="results/rand_slip")
    p.add_argument("--window", type=float, default=0.5, help="m driven per open-loop window")
    p.add_argument("--save", default=None, help="write the randomized fit as a stable model directory here")
    args = p.parse_args(argv)
    dataset = data_lib.load(args.data)
    train, test = dataset.split("train"), dataset.split("test")
    if not any(t.physics and "friction_block_bumper" in t.physics for t in train):
        raise ValueError(f"{args.data} has no drawn block-bumper friction: generate it with data.randomize")
    if not test:
        raise ValueError(f"{args.data} has no held-out trajectory to judge the fits on: generate more trajectories")
    scene = dataset.manifest.get("config", {}).get("scene", {})
    nominal = SceneConfig()
    ref = (
        scene.get("friction_block_bumper", nominal.friction_block_bumper),
        scene.get("friction_block_ground", nominal.friction_block_ground),
    )
    fits = {
        "glued": np.zeros(3),
        "nominal law": np.asarray(solve_slip(*slip_regression(train))),
        "randomized law": np.asarray(solve_slip(*slip_regression(train, ref))),
    }
    held_out = [held_out_rows(t, ref) for t in test]  # once: every fit is judged on the same rows
    x, y = np.concatenate([h[0] for h in held_out]), np.concatenate([h[1] for h in held_out])
    rows = []
    for name, coef in fits.items():
        coef9 = as_nine(coef)
        row = {"model": name, "period rms (mm)": 1e3 * float(np.sqrt(np.mean((x @ coef9 - y) ** 2)))}
        errors = [window_errors(hx @ coef9, hy, hd, args.window) for hx, hy, hd in held_out]
        for factor, label in (("friction_block_bumper", "mu_b"), ("friction_block_ground", "mu_g")):
            per_bin: dict[str, list[float]] = {}
            for t, errs in zip(test, errors):
                per_bin.setdefault(friction_bin(t.physics[factor]), []).extend(errs)
            for b, errs in sorted(per_bin.items()):
                row[f"{label} {b} (cm)"] = 100 * float(np.mean(errs)) if errs else None
        rows.append(row)
    columns = list(rows[0])
    print(f"held-out slide error per {args.window} m window, {len(test)} trajectories, reference frictions {ref}")
    _common.print_table(rows, columns)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    record = {
        "rows": rows,
        "fits": {k: v.tolist() for k, v in fits.items()},
        "reference": ref,
        "device": _common.device_info(),
    }
    (out / "slip.json").write_text(json.dumps(record, indent=2))
    if args.save:
        c = fits["randomized law"]
        model = StableModel(
            dt=dataset.dt,
            config=StableConfig(
                slip=tuple(c[:3]), slip_bumper=tuple(c[3:6]), slip_ground=tuple(c[6:]), slip_reference=ref
            ),
        )
        checkpoint.save(Path(args.save), model, None, meta={"scene": scene, "data": str(args.data)})
        print(f"saved {args.save}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
