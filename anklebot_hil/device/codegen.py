"""``python -m anklebot_hil.device.codegen``: write (or check) :mod:`~anklebot_hil.device.dbc_codecs`,
the codecs :mod:`~anklebot_hil.device.codec` generates for the package DBC (a test fails when it is stale).

Its own module because it loads the DBC through :mod:`~anklebot_hil.device.protocol`, which imports the
codec module and the generated codecs."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from anklebot_hil.device.codec import module_source
from anklebot_hil.device.protocol import load_dbc

GENERATED = Path(__file__).with_name("dbc_codecs.py")


def main(argv: list[str] | None = None) -> int:
    """Write (or, with ``--check``, compare) :mod:`~anklebot_hil.device.dbc_codecs` from the package DBC."""
    ap = argparse.ArgumentParser(prog="python -m anklebot_hil.device.codegen", description=main.__doc__)
    ap.add_argument("--check", action="store_true", help="exit 1 if the file differs, write nothing")
    args = ap.parse_args(argv)
    text = module_source(load_dbc().messages)
    if args.check:
        same = GENERATED.exists() and GENERATED.read_text() == text
        print(f"{GENERATED}: {'up to date' if same else 'stale: run python -m anklebot_hil.device.codegen'}")
        return 0 if same else 1
    GENERATED.write_text(text)
    print(f"wrote {GENERATED}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
