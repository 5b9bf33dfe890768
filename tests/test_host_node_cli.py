"""`cangrip host` as its own process: READY once listening, one JSON summary line after SIGTERM, exit 0;
a bad bus spec or scenario is a one-line error with exit 2."""

from __future__ import annotations

import json

from proc_helpers import reaped, start, stop, wait_ready


def test_ready_then_json_summary_on_sigterm() -> None:
    with reaped(start("host", "--bus", "virtual:host-cli-test", "--scenario", "default")) as proc:
        wait_ready(proc)
        out, err = stop(proc)
    assert proc.returncode == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 1
    summary = json.loads(lines[0])
    assert summary["host_ticks"] == 0 and summary["frames_received"] == 0  # nobody else on its bus
    assert set(summary["fingers"]) == {"1", "2", "3"}
    assert all(f["presence"] == "unseen" for f in summary["fingers"].values())


def test_bad_arguments_are_one_line_errors() -> None:
    for args, needle in ((("--bus", "bogus:x"), "--bus"), (("--bus", "virtual:x", "--scenario", "/no/such.yaml"),
                                                            "scenario")):
        proc = start("host", *args)
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 2, (out, err)
        assert len(err.strip().splitlines()) == 1 and needle in err and err.startswith("cangrip host:")
