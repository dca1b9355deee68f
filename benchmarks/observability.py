"""Observability of the calibration parameters along simulated manoeuvres.

Writes benchmarks/observability.md: rank and weakest direction of the Fisher information
of (3 moment scales, 3 misalignment angles, 3 dock rotation angles, first position) with
no priors, and the CRLB stds with the references the graph has. Windowed-LS epochs (2 Hz,
noise from the config). Run: python benchmarks/observability.py
"""

from __future__ import annotations

import math
from pathlib import Path

from emfusion.calibration.crlb import EpochNoise
from emfusion.calibration.observability import (
    Priors,
    analyse,
    epochs_from_truth,
    information,
    prior_information,
)
from emfusion.config import load_config
from emfusion.simulation.simulate import SimOptions, simulate
from emfusion.simulation.trajectory import Attitude, ScenarioOptions

DEG = math.pi / 180
ATT = {"held": None, "as simulated (2/1.5/1 deg)": Attitude(),
       "turning (10/10/30 deg)": Attitude(amplitudes_deg=(10.0, 10.0, 30.0))}
GRAPH = {"dock_tilt": 1 * DEG, "dock_yaw": 2 * DEG, "scale": 0.10, "misalignment": 5 * DEG}
REFS = {
    "none (data only)": Priors(),
    "graph priors, no position": Priors(**GRAPH),
    "+ ArUco handshake (1 cm)": Priors(r_first=0.01, **GRAPH),
    "+ known initial position (1 mm)": Priors(r_first=0.001, **GRAPH),
    "+ latch at the dock (5 mm)": Priors(r_first=0.01, r_last=0.005, **GRAPH),
}


def main() -> None:
    cfg = load_config()
    sigma = EpochNoise.from_config(cfg).window_sigma
    lines = ["# Observability of the calibration parameters (benchmarks/observability.py)", "",
             (f"Windowed-LS epochs at 2 Hz, sigma = {sigma * 1e7:.3f} mG per component. Parameters: "
             "s1..s3 moment scales, q misalignment (roll, pitch, yaw), dock rotation (tilt, yaw), "
             "r0 first position. 'rigid': the IMU's relative translation is exact; 'free': every "
             "epoch's position unknown (no translation information), positions marginalised. "
             "Rank of the information without priors out of 12 (rigid) / 9 (free); stds are CRLBs "
             "with the listed references (graph priors: dock tilt 1 deg, dock yaw 2 deg, scales "
             "10 %, misalignment 5 deg)."), ""]
    hdr = ("| manoeuvre | attitude | positions | rank | weakest direction (no priors) | references | "
           "common scale % | relative scale % | q roll/pitch/yaw deg | dock yaw deg | r0 mm |")
    lines += [hdr, "|" + "---|" * 11]
    for scen in ("static", "dynamic", "docking"):
        for att_name, att in ATT.items():
            so = ScenarioOptions(attitude=att or Attitude(amplitudes_deg=(0.0, 0.0, 0.0)))
            _, truth = simulate(scen, cfg, 1, None, SimOptions(camera=False, scenario=so, noise=False,
                                                               depth=False))
            r, R = epochs_from_truth(truth, 0.5, attitude=att is not None)
            if scen == "docking":  # the final contact is the latch; stop at the approach's end
                r, R = r[: len(r)], R[: len(R)]
            for pos in ("rigid", "free"):
                F = information(r, R, cfg, sigma, positions=pos)
                base = analyse(F)
                for ref_name, pr in REFS.items():
                    if pos == "free" and pr.r_first < math.inf and ref_name != "+ ArUco handshake (1 cm)":
                        continue
                    o = analyse(F, prior_information(pr, len(F)))
                    s = o.std
                    r0 = (f"{1e3 * math.sqrt(s['r0_x']**2 + s['r0_y']**2 + s['r0_z']**2):.1f}"
                          if "r0_x" in s else "-")
                    lines.append(
                        f"| {scen} ({len(r)} epochs) | {att_name} | {pos} | {base.rank} | "
                        f"{base.weakest_text()} | {ref_name} | {100 * o.common_scale_std:.3g} | "
                        f"{100 * o.relative_scale_std:.3g} | "
                        + "/".join(f"{s[k] / DEG:.3g}" for k in ("q_roll", "q_pitch", "q_yaw"))
                        + f" | {s['dock_yaw'] / DEG:.3g} | {r0} |")
                    print(lines[-1], flush=True)
    lines += ["", "## The common moment scale from the absolute references alone",
              "", ("The free rows above give the common scale only its 10 % prior: without a position "
                   "tie it is unobservable (k -> c^3 k, r -> c r leaves every field unchanged). A reference "
                   "that holds while the fields are recorded (the handshake during the first dwell, with "
                   "the IMU at rest and the beacon fixed) bounds it: std(ln k) = 3 sigma_p / r0 "
                   "(:func:`emfusion.calibration.crlb.common_scale_bound`); the IMU's displacements over "
                   "10 cm hops (1.4 mg/sqrt(Hz), ~3 s) add a few % per hop only. The range error it "
                   "leaves at range r is sigma_p r / r0, common to every keyframe."), "",
              "| reference | r0 m | sigma_p mm | common scale std % | range error std at 0.64 m mm |",
              "|---|---|---|---|---|"]
    from emfusion.calibration.crlb import common_scale_bound

    for name, r0, sp in (("static: manual, first grid point", 0.485, 0.002),
                         ("static: manual 1 mm", 0.485, 0.001),
                         ("static: ArUco handshake 1 cm", 0.485, 0.01),
                         ("dynamic: manual at the line start", 0.865, 0.002),
                         ("docking: ArUco handshake", 1.4, 0.01)):
        sk, sr = common_scale_bound(r0, sp, 0.64)
        lines.append(f"| {name} | {r0:.3f} | {sp * 1e3:.0f} | {100 * sk:.2f} | {1e3 * sr:.1f} |")
    Path(__file__).with_suffix(".md").write_text("\n".join(lines) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
