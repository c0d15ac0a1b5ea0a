"""``nrio-import FORMAT SRC DST``: convert a dataset's original files to the generic format."""

from __future__ import annotations

import argparse
import sys

IMPORTERS = {"planar-cuhksz": "nrio.data.importers.planar_cuhksz"}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="nrio-import", description=__doc__)
    parser.add_argument("format", choices=sorted(IMPORTERS), help="the dataset's original format")
    parser.add_argument("src", help="folder of the original dataset")
    parser.add_argument("dst", help="output folder (one sequence directory per track)")
    parser.add_argument("--no-compress", action="store_true", help="write plain .csv, not .csv.gz")
    args = parser.parse_args(argv)
    import importlib

    from nrio.data.errors import DataFormatError

    module = importlib.import_module(IMPORTERS[args.format])
    try:
        paths = module.import_dataset(args.src, args.dst, compress=not args.no_compress)
    except DataFormatError as e:
        print(f"nrio-import: error: {e}", file=sys.stderr)
        return 2
    for p in paths:
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
