"""Benchmark: tracking and detection at each control rate, and the joint step response (figures, not timings).

Run: .venv/bin/python benchmarks/bench_tracking.py [--rates 100,250,500,1000] [--steps-only]

1. The default scenario (hil_sim/scenarios/default.yaml: a disc carried 18 mm, joint 2 of finger 2 seized at
   3 s) run in-process at each control rate: each finger's tip RMS error against its target, the object's
   pose RMS error against the plan, the outcome, and the seizure's detection latency (report.json's
   ``faults_detected``).
2. Two successive 0.1 rad steps on every joint of one finger on the plant (no object, encoder noise on,
   Coulomb friction 5 mN·m), the MCU running its finger's datasheet model (hil_sim/finger_loop.py): the
   settling time to 2 % and the final error 0.4 s after each target (the plant's true angles), at each rate;
   and the same without the integral and the Coulomb compensation (the dead band it removes).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import cangrip
from cangrip.firmware_py.gains import DATASHEET, GainSet, MotionGains
from cangrip.firmware_py.model import RigidModel
from cangrip.firmware_py.statemachine import McuConfig
from cangrip.hil_sim.api import replace_scenario
from cangrip.hil_sim.finger_loop import double_step


def datasheet_model(coulomb: bool = True) -> RigidModel:
    d = DATASHEET
    return RigidModel(mass_kg=d.mass_kg, com_m=d.com_m, inertia_kgm2=d.inertia_kgm2,
                      armature_kgm2=d.rotor_inertia_kgm2, damping_nms=d.viscous_nms,
                      coulomb_nm=d.coulomb_nm if coulomb else (0.0, 0.0, 0.0))


def scenario_rows(rates: list[float]) -> None:
    print("default scenario at each control rate (in-process, lockstep)")
    print(f"{'rate Hz':>8}  {'tip RMS F1/F2/F3 mm':>24}  {'object RMS mm':>13}  {'outcome':>8}  "
          f"{'seizure detected after ms':>25}  {'wall s':>6}")
    base = cangrip.load_scenario("default")
    for hz in rates:
        sc = replace_scenario(base, control_rate_hz=hz)
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            cangrip.run(sc, Path(tmp) / "out")
            wall = time.perf_counter() - t0
            d = json.loads((Path(tmp) / "out" / "report.json").read_text(encoding="utf-8"))
        tips = "/".join(f"{f['tip_rms_error_m'] * 1e3:.3f}" for f in d["fingers"])
        lat = [e["latency_s"] for e in d["faults_detected"] if e.get("fault") == "JOINT_BLOCKED"]
        lat_s = f"{lat[0] * 1e3:.0f}" if lat else "not detected"
        print(f"{hz:>8g}  {tips:>24}  {d['object']['pose_rms_error_m'] * 1e3:>13.3f}  {d['outcome']:>8}  "
              f"{lat_s:>25}  {wall:>6.1f}")


def step_rows(rates: list[float]) -> None:
    print()
    print("two 0.1 rad joint steps (one finger on the plant, encoder noise, Coulomb 5 mN*m); worst joint")
    print(f"{'rate Hz':>8}  {'law':>34}  {'settle 1st ms':>13}  {'settle 2nd ms':>13}  "
          f"{'final err 1st mrad':>18}  {'final err 2nd mrad':>18}")
    laws = (("integral + Coulomb compensation", McuConfig(model=datasheet_model())),
            ("neither (the dead band)", McuConfig(model=datasheet_model(coulomb=False),
                                                  gains=GainSet(motion=MotionGains(ki=(0.0, 0.0, 0.0))))))
    for hz in rates:
        for name, cfg in laws:
            a, b = double_step(cfg, window_s=0.4, dt_s=1.0 / hz)
            print(f"{hz:>8g}  {name:>34}  {max(a.settle_s) * 1e3:>13.0f}  {max(b.settle_s) * 1e3:>13.0f}  "
                  f"{max(a.final_err_rad) * 1e3:>18.3f}  {max(b.final_err_rad) * 1e3:>18.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rates", default="100,250,500,1000", help="control rates, Hz")
    ap.add_argument("--steps-only", action="store_true", help="only the step responses")
    a = ap.parse_args()
    rates = [float(r) for r in a.rates.split(",") if r]
    if not a.steps_only:
        scenario_rows(rates)
    step_rows(rates)


if __name__ == "__main__":
    main()
