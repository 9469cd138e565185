"""`mcu-bridge schema`: write the JSON Schema of every payload and command."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("schema", help="write JSON Schemas of every payload and command")
    p.add_argument("--out", default="schemas", help="directory (default: schemas)")
    p.set_defaults(func=cmd_schema)


def cmd_schema(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"mcu-bridge schema: --out {out} is a file; give a directory", file=sys.stderr)
        return 2
    from ..common.schemas import schemas

    docs = schemas()
    try:
        out.mkdir(parents=True, exist_ok=True)
        for name, schema in docs.items():
            (out / f"{name}.json").write_text(json.dumps(schema, indent=2, sort_keys=True) + "\n")
    except OSError as e:
        print(f"mcu-bridge schema: cannot write to {out}: {e.strerror or e}", file=sys.stderr)
        return 1
    print(f"wrote {len(docs)} schemas to {out}/")
    return 0
