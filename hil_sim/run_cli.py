"""`cangrip run`: the main job — a whole scenario, with progress, a summary, a candump log, a report and a plot."""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import pickle
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import can

from cangrip.dbc.candump import LogFrame
from cangrip.dbc.logs import LogReadError, format_for_write, open_log, write_log
from cangrip.dbc.transport import configured_spec, make_bus, parse_bus_spec
from cangrip.hil_sim.cli_bus import add_bus_argument
from cangrip.hil_sim.interrupts import exit_status, run_stoppable, signal_name
from cangrip.hil_sim.outdir import LOCK_NAME, OutputDir, OutputError
from cangrip.hil_sim.scenario import Scenario, SchemaError, builtin_scenarios, load_scenario, write_scenario
from cangrip.hil_sim.yamlschema import check_number

HELP = "run a scenario (default: the built-in one): summary, DIR/run.log, report.json, series.csv, run.png"

#: exit status of a run that ran to its end but whose object was dropped or released (not a success)
EXIT_OBJECT_LOST = 3
#: the longest lockstep deadline ``--deadline`` takes, s
MAX_DEADLINE_S = 3600.0


def probe_bus(spec: str) -> None:
    """Open and close the bus once, so that a bus that cannot be had is one line with a hint before any node
    process starts. :raises can.CanError: it cannot be opened (the message says why and what to do)."""
    try:
        make_bus(spec).shutdown()
    except can.CanError as exc:
        kind = parse_bus_spec(spec)["interface"]
        hint = {"socketcan": "on Linux: sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link "
                             "set up vcan0 (python -m cangrip.hil_sim.vcan says what is missing here)",
                "remote": "no python-can-remote server there; --bus remote makes the launcher serve its own"}
        raise can.CanInitializationError(f"--bus {spec}: cannot open it ({exc}); {hint.get(kind, 'check the bus')}"
                                         ) from None


#: the files a run writes itself: ``--log`` may not name one
RUN_FILES = ("run.log", "report.json", "scenario.yaml", "run.png")


def check_log_name(name: str) -> None:
    """``--log NAME.EXT``: a plain file name (written into --out) with an extension of a writable log format.
    :raises ValueError: one line saying what is wrong."""
    if not name or Path(name).name != name or name in (".", ".."):
        raise ValueError(f"--log {name!r}: a file name without a folder (it is written into --out)")
    if name in RUN_FILES or name.startswith(".partial-") or name == LOCK_NAME:
        raise ValueError(f"--log {name!r}: the run writes that file itself")
    try:
        format_for_write(name)
    except LogReadError as exc:
        raise ValueError(f"--log {exc}") from None


def export_log(folder: Path, name: str) -> None:
    """Write folder/run.log's frames again as folder/NAME in the format NAME's extension names; a frame the
    format cannot hold (e.g. an error frame in TRC) is left out and counted on standard error."""
    frames = (e.msg for e in open_log(folder / "run.log") if isinstance(e, LogFrame))
    result = write_log(frames, folder / name)
    if result.dropped:
        what = ", ".join(f"{n} {why}s" for why, n in sorted(result.dropped.items()))
        print(f"cangrip run: --log {name}: {result.format.title} cannot hold {what}: left out "
              f"({result.written} frames written)", file=sys.stderr)


class PlotProcess:
    """run.png drawn by a second process (``python -m cangrip.hil_sim.plot``), started before the run: it
    imports matplotlib while the simulation runs (on another core, if there is one), then draws what
    :meth:`__call__` sends it; :meth:`wait` collects it. Where no process can be started, the figure is
    drawn here, as before."""

    def __init__(self) -> None:
        import cangrip

        root = str(Path(cangrip.__file__).resolve().parents[1])  # the child imports the same cangrip
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p))
        self._stderr = tempfile.TemporaryFile()  # noqa: SIM115  # closed by wait() or close()
        self.proc: subprocess.Popen[bytes] | None
        try:
            self.proc = subprocess.Popen([sys.executable, "-m", "cangrip.hil_sim.plot"], stdin=subprocess.PIPE,
                                         stdout=subprocess.DEVNULL, stderr=self._stderr, env=env,
                                         start_new_session=True)  # Ctrl-C stops the run, which ends the child
        except OSError:
            self.proc = None
        self.sent = False

    def __call__(self, scenario: Scenario, log: Any, report: dict[str, Any], path: Path, *,
                 plan: Any = None) -> None:
        """``plot_run``'s arguments: hand them to the drawing process (or draw here)."""
        if self.proc is None or self.proc.stdin is None:
            from cangrip.hil_sim.plot import plot_run

            plot_run(scenario, log, report, path, plan=plan)
            return
        job = pickle.dumps((scenario, log, report, str(path), plan), protocol=pickle.HIGHEST_PROTOCOL)
        try:
            self.proc.stdin.write(job)
            self.proc.stdin.close()
            self.sent = True
        except OSError:  # the child died before: wait() says why
            self.sent = True

    def wait(self) -> str | None:
        """Wait for the drawing process; None if it drew run.png (or was never sent anything), else why not
        (its last line of standard error)."""
        if self.proc is None:
            return None
        if not self.sent:
            self.close()
            return None
        rc = self.proc.wait()
        self._stderr.seek(0)
        err = self._stderr.read().decode(errors="replace").strip().splitlines()
        self._stderr.close()
        if rc == 0:
            return None
        return (err[-1] if err else "") + f" (drawing process exit {rc})"

    def close(self) -> None:
        """Stop the drawing process without a figure (the run failed or was interrupted)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        if not self._stderr.closed:
            self._stderr.close()


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", default="default",
                        help=f"a scenario YAML file or a built-in name ({', '.join(builtin_scenarios())})")
    parser.add_argument("--out", default="out", metavar="DIR", help="output folder (default: out)")
    parser.add_argument("--seed", type=int, help="override the scenario's seed")
    parser.add_argument("--duration", type=float, metavar="S", help="override the scenario's duration, s")
    parser.add_argument("--realtime", action="store_true", help="pace ticks by the wall clock")
    parser.add_argument("--processes", action="store_true",
                        help="one OS process per node (needs --bus socketcan:IFACE or remote:...)")
    add_bus_argument(parser, help="virtual (in-process, the default without --processes), or with --processes: "
                     "remote (the launcher serves its own channel on 127.0.0.1), remote:ws://127.0.0.1:PORT, "
                     "socketcan:vcan0 or any python-can INTERFACE[:CHANNEL][,KEY=VALUE...] (docs/buses.md); "
                     "--processes without --bus: python-can's configuration (CAN_INTERFACE, ~/.canrc)")
    parser.add_argument("--io-bus", default=None, metavar="SPEC",
                        help="with --processes and a split-layout scenario: the plant I/O bus (e.g. "
                             "socketcan:vcan1), logged to run-io.log; --bus is then the control bus")
    parser.add_argument("--deadline", type=float, default=0.5, metavar="S",
                        help="lockstep: longest wall-clock wait for a tick's frames before they count as "
                             "missing, s (default 0.5; raise it on a slow or emulated machine)")
    parser.add_argument("--keys", metavar="FILE",
                        help="authenticate every host command (AES-CMAC, docs/security.md) with the per-finger keys "
                             "of this JSON key file (overrides the scenario's security.keys)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--no-plot", action="store_true", help="skip run.png")
    parser.add_argument("--log", metavar="NAME.EXT",
                        help="also write the run's frames to DIR/NAME.EXT in the format its extension names: .asc, "
                             ".blf, .trc, .csv, .db, .mf4 (asammdf), .txt (classic candump), .log (candump -L); "
                             "run.log is written as always")


def main(args: argparse.Namespace) -> int:
    plotter = None if args.no_plot else PlotProcess()  # first: its imports overlap everything below
    try:
        return _main(args, plotter)
    finally:
        if plotter is not None:
            plotter.close()


def _main(args: argparse.Namespace, plotter: PlotProcess | None) -> int:
    from cangrip.hil_sim.launcher import run_inprocess, write_outputs
    from cangrip.hil_sim.report import SUCCESS_OUTCOMES, format_summary

    try:
        scenario = load_scenario(args.scenario)
    except SchemaError as exc:
        print(f"cangrip run: {exc}", file=sys.stderr)
        return 2
    changes: dict[str, object] = {}
    try:  # every flag checked, like the file's values, before anything runs or is written
        if args.seed is not None:
            changes["seed"] = int(check_number(Scenario, "seed", args.seed, "--seed"))
        if args.duration is not None:
            changes["duration_s"] = check_number(Scenario, "duration_s", args.duration, "--duration")
        if not (math.isfinite(args.deadline) and 0.0 < args.deadline <= MAX_DEADLINE_S):
            raise SchemaError(f"--deadline {args.deadline!r}: expected a number of seconds in (0, {MAX_DEADLINE_S:g}]")
        if args.bus is None:  # in-process unless --processes; then python-can's configuration, if any
            args.bus = (configured_spec() if args.processes else None) or "virtual"
        # "remote" alone: the launcher serves its own python-can-remote channel on 127.0.0.1
        own_server = args.bus == "remote" or args.bus.startswith("remote:auto")
        in_process = not own_server and parse_bus_spec(args.bus)["interface"] == "virtual"
        if not args.processes and not in_process:
            raise SchemaError(f"--bus {args.bus}: a bus other than virtual needs --processes")
        if args.processes and in_process:
            raise SchemaError(f"--processes --bus {args.bus}: a virtual bus does not cross processes; use "
                              "socketcan:IFACE (Linux vcan, see python -m cangrip.hil_sim.vcan) or "
                              "remote:ws://127.0.0.1:PORT")
        if args.processes and not own_server:
            probe_bus(args.bus)
        if args.log is not None:
            check_log_name(args.log)
        keys = args.keys if args.keys is not None else scenario.security.keys
        if keys:
            from cangrip.dbc.secoc import KeyStore
            from cangrip.hil_sim.scenario import SecurityConfig

            KeyStore.load(keys)  # a key file that cannot be used stops the run before anything is written
            if args.processes:
                raise SchemaError("security.keys / --keys: authenticated commands run in-process only so far "
                                  "(the node processes take no key file yet)")
            changes["security"] = SecurityConfig(str(Path(keys).resolve()))
    except (SchemaError, ValueError) as exc:
        print(f"cangrip run: {exc}", file=sys.stderr)
        return 2
    except can.CanError as exc:
        print(f"cangrip run: {exc}", file=sys.stderr)
        return 1
    if args.realtime:
        changes["mode"] = "realtime"
    if changes:
        try:
            scenario = dataclasses.replace(scenario, **changes)  # type: ignore[arg-type]
        except (TypeError, ValueError) as exc:
            print(f"cangrip run: {exc}", file=sys.stderr)
            return 2
    from cangrip.host.scenario_map import host_setup

    if scenario.bus.layout == "split" and args.processes and not args.io_bus:
        print(f"cangrip run: {args.scenario}: bus.layout split needs --io-bus SPEC with --processes (the plant "
              "I/O bus, e.g. socketcan:vcan1)", file=sys.stderr)
        return 2
    if args.io_bus is not None and scenario.bus.layout != "split":
        print(f"cangrip run: --io-bus {args.io_bus}: the scenario's bus.layout is not split", file=sys.stderr)
        return 2

    try:  # everything the scenario names (trajectory file, grasp within reach) before anything runs
        host_setup(scenario)
    except (ValueError, OSError) as exc:
        print(f"cangrip run: {args.scenario}: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    progress = not args.no_progress and sys.stderr.isatty()
    mode = f"processes on {args.bus}" if args.processes else "in-process virtual bus"
    t0 = time.perf_counter()  # SIGTERM raises Interrupted from here on (cli.main)
    frames: list[can.Message] | None = None  # the frames of run.log as they are written (in-process runs)
    plot_error: str | None = None
    try:
        with OutputDir(out) as od:
            write_scenario(scenario, od.staging / "scenario.yaml")  # what ran, seed included: replay --drive reads it
            try:
                if args.processes:
                    from cangrip.hil_sim.multiproc import run_processes

                    summaries, wall = run_processes(scenario, args.scenario, od.staging, bus_spec=args.bus,
                                                    progress=progress, deadline_s=args.deadline,
                                                    io_bus_spec=args.io_bus)
                else:  # a run with bus faults has its log written by hil_sim.reliability: the report reads it
                    frames = None if scenario.bus_faults else []
                    summaries, wall = run_stoppable(run_inprocess(scenario, od.staging, progress=progress,
                                                                deadline_s=args.deadline, frames=frames))
            except KeyboardInterrupt as exc:  # SIGINT, or SIGTERM as Interrupted
                why = signal_name(exc)
                report = write_outputs(scenario, od.staging, {}, time.perf_counter() - t0, mode=mode, plot=False,
                                       extra={"complete": False, "interrupted_by": why}, frames=frames)
                od.commit()
                print(f"cangrip run: interrupted by {why} at {report['duration_s']:.3f} s of {scenario.duration_s:g} s "
                      f"simulated; {out / 'run.log'} and {out / 'report.json'} hold what ran (complete: false)",
                      file=sys.stderr)
                return exit_status(why)
            report = write_outputs(scenario, od.staging, summaries, wall, mode=mode,
                                   plot=False if plotter is None else plotter, extra={"complete": True},
                                   frames=frames)
            if args.log is not None:  # while run.png is drawn
                export_log(od.staging, args.log)
            plot_error = None if plotter is None else plotter.wait()
            if plot_error is not None:  # no half-written figure
                (od.staging / "run.png").unlink(missing_ok=True)
            od.commit()
    except OutputError as exc:
        print(f"cangrip run: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a full disk or a folder gone mid-run: an error, never a silently short log
        print(f"cangrip run: --out {out}: cannot write {exc.filename or ''}: {exc.strerror or exc}".replace("  ", " "),
              file=sys.stderr)
        return 1
    print(format_summary(report))
    buses = summaries.get("buses") if isinstance(summaries.get("buses"), dict) else None
    if buses:  # the split layout: the load of each bus (the summary's bus line is both together)
        print("buses (split layout): " + ", ".join(
            f"{name} {b['frames']} frames, load {b['load_percent']:.1f} % of {scenario.bus.bitrate / 1e6:g} Mbit/s"
            for name, b in buses.items()) + f"; plant I/O log {out / 'run-io.log'}")
    print(f"\nwrote {out / 'run.log'}, {out / 'report.json'}, {out / 'series.csv'}, {out / 'scenario.yaml'}"
          + ("" if args.no_plot or plot_error is not None else f", {out / 'run.png'}")
          + ("" if args.log is None else f", {out / args.log}"))
    failed = {n: s["error"] for n, s in summaries.items() if isinstance(s, dict) and s.get("error")}
    if "error" in summaries:
        failed["launcher"] = summaries["error"]
    if plot_error is not None:
        failed["run.png"] = f"not drawn: {plot_error}"
    for name, why in failed.items():
        print(f"cangrip run: {name}: {why}", file=sys.stderr)
    if failed:
        return 1
    outcome = report["outcome"]
    if outcome not in SUCCESS_OUTCOMES:  # the run ran to its end, but the object did not stay in the fingers
        why = next((f"t={d['t_s']:.3f} s {d['action']}: {d['reason']}" for d in report.get("decisions", [])
                    if d.get("action") == "release"), "no RELEASE decision")
        print(f"cangrip run: the object was {outcome} ({why}); exit {EXIT_OBJECT_LOST}", file=sys.stderr)
        return EXIT_OBJECT_LOST
    return 0
