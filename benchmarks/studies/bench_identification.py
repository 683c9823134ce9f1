"""Closed-loop identification: does the offset-free model recover a known plant's gains?

    python -m benchmarks.studies.bench_identification [--coils 80] [--dither 0.01 0.03]

A linear stand (one strip width, no hardness, no force-bending coupling: the efficiency
matrix is the same for every coil) is rolled under the factory PI with each ``--dither``
(``data.controller.dither_frac``), logged as ``flatness-data mdp=history`` logs it, and the
offset-free ensemble (:mod:`flatness.models.offset_free`) is fitted with its defaults and
with each of its two bias-removing choices switched off (no disturbance model:
``ar_order=0``; the head end fitted: ``skip_head=0``), plus ``delay=0``. It prints, per fit,
each actuator's largest steady-state gain over the true one (1 is exact) and the members'
spread of it relative to the true gain.
"""

from __future__ import annotations

import argparse
import tempfile

import numpy as np
import torch

from flatness.cli.compose import build_and_load, compose_config
from flatness.data.replay import split_view
from flatness.models.offset_free import OffsetFreeParams, fit_offset_free
from flatness.plant.mill import MillParams
from flatness.plant.twin import legendre_basis
from flatness.stand import paper

LINEAR = [
    "data.mill.hardness_sd=0.0",
    "data.mill.width_range_mm=[1200.0,1200.0]",
    "data.mill.bending_force_coeff_per_kN=0.0",
]
FITS = {
    "default (GLS, head end left out)": {},
    "no disturbance model (ar_order 0)": {"ar_order": 0},
    "head end fitted (skip_head 0)": {"skip_head": 0},
    "delay 0": {"delay": 0},
    "plain least squares (all three)": {"ar_order": 0, "skip_head": 0, "delay": 0},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--coils", type=int, default=80)
    ap.add_argument("--dither", type=float, nargs="+", default=[0.01, 0.03])
    args = ap.parse_args()
    mill = MillParams()
    sensors = legendre_basis(torch.tensor(paper().positions)).double()
    eff = np.stack([mill.eff_force, mill.eff_wr, mill.eff_ir, mill.eff_tilt], -1)
    true = sensors @ torch.tensor(eff).double()  # [sensors, actuators]
    main_sensor, cols = true.abs().argmax(0), torch.arange(4)
    print("gain ratio estimated / true, per actuator (force, WR, IR, tilt); member spread")
    with tempfile.TemporaryDirectory() as tmp:
        for dither in args.dither:
            cfg = compose_config(
                "mdp=history",
                f"data.num_coils={args.coils}",
                f"data.controller.dither_frac={dither}",
                *LINEAR,
                cache_dir=tmp,
            )
            _, td, meta = build_and_load(cfg)
            train, val = split_view(td, meta, "train"), split_view(td, meta, "val")
            for name, kw in FITS.items():
                model, _ = fit_offset_free(train, val, meta, OffsetFreeParams(**kw))
                gains = model.steady_gains(model.elites).double()[:, main_sensor, cols]
                ratio = gains.mean(0) / true[main_sensor, cols]
                spread = gains.std(0) / true[main_sensor, cols].abs()
                r = " / ".join(f"{v:.2f}" for v in ratio)
                sd = " / ".join(f"{v:.3f}" for v in spread)
                print(f"dither {dither:.2f}  {name:36s} {r}   spread {sd}")


if __name__ == "__main__":
    main()
