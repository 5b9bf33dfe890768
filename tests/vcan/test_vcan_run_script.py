"""hil_sim/vcan/run-tests.sh refuses to run loudly, with one line naming the reason, instead of skipping."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

pytestmark = pytest.mark.vcan

SCRIPT = Path(__file__).resolve().parents[2] / "hil_sim" / "vcan" / "run-tests.sh"


def _run(tmp_path: Path, **env: str) -> subprocess.CompletedProcess[str]:
    full_env = {**os.environ, "CANGRIP_VCAN_RESULTS": str(tmp_path / "res"), "CANGRIP_VCAN_NO_INSTALL": "1"}
    full_env.update(env)
    return subprocess.run(
        ["bash", str(SCRIPT)], capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL,
        env=full_env,
    )


def test_unknown_mode_is_refused_in_one_line(tmp_path: Path) -> None:
    proc = _run(tmp_path, CANGRIP_VCAN_MODE="bogus")
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "vcan: FAILED: CANGRIP_VCAN_MODE=bogus: expected auto, native or vm"
    ]


def test_vm_without_a_bootable_kernel_fails_instead_of_skipping(tmp_path: Path) -> None:
    venv_bin = SCRIPT.parents[2] / ".venv" / "bin"
    needed = [shutil.which("qemu-system-x86_64"), shutil.which("busybox"), shutil.which("candump"),
              shutil.which("canplayer"), (venv_bin / "vng").exists() or None]
    if None in needed:
        pytest.skip("the VM tools are not all installed here, so the script would stop earlier (NO_INSTALL)")
    missing = tmp_path / "vmlinuz-0.0.0-amd64"
    proc = _run(tmp_path, CANGRIP_VCAN_MODE="vm", CANGRIP_VCAN_KERNEL=str(missing))
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"vcan: FAILED: guest kernel {missing} does not exist or is not readable"
    ]
    assert not (tmp_path / "res" / "rc").exists()  # no guest ran, so no status was invented
