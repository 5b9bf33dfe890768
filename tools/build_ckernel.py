"""Build the plant's C kernel in place (hil_sim/plant/_ckernel*.so beside the numba kernels), for a checkout
that is not (re)installed: ``python tools/build_ckernel.py``. The extension and its flags are setup.py's;
unlike ``pip install`` this fails loudly when the compiler does. ``--clean`` removes the built files (the
plant then runs its numba kernels)."""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PLANT = ROOT / "hil_sim" / "plant"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clean", action="store_true", help="remove the built extension instead")
    args = ap.parse_args(argv)
    if args.clean:
        for f in [*PLANT.glob("_ckernel*.so"), *PLANT.glob("_ckernel*.pyd")]:
            f.unlink()
            print(f"removed {f.relative_to(ROOT)}")
        return 0
    spec = importlib.util.spec_from_file_location("cangrip_setup", ROOT / "setup.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # defines EXTENSIONS and BuildExt; setup() runs only as __main__
    from setuptools import Distribution

    for ext in mod.EXTENSIONS:
        ext.optional = False
    dist = Distribution({"name": "cangrip", "ext_modules": mod.EXTENSIONS, "cmdclass": {"build_ext": mod.BuildExt},
                         "package_dir": {"cangrip": "cangrip", "cangrip.hil_sim": "hil_sim"}})
    dist.script_args = ["build_ext", "--inplace", "--force", "--build-temp", str(ROOT / "build" / "ckernel")]
    import os

    cwd = os.getcwd()
    os.chdir(ROOT)
    try:
        dist.parse_command_line()
        dist.run_commands()
    finally:
        os.chdir(cwd)
    built = sorted(p.name for p in PLANT.glob("_ckernel*") if p.suffix in (".so", ".pyd"))
    print(f"built hil_sim/plant/{built[0] if built else '?'}")
    return 0 if built else 1


if __name__ == "__main__":
    sys.exit(main())
