"""A corpus of tracks files for timing `python -m visionnet_py.batch`: every test file of
data/eth_ucy cut into pieces of `--frames` consecutive unique frames, one file per piece,
keeping the pieces in which some agent is seen in all of the last 8 frames (so that
`visionnet predict` has a target).

    python3 bench/batch_corpus.py /tmp/corpus --frames 60
    python -m visionnet_py.batch predict /tmp/corpus --out /tmp/pred --workers 1
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def pieces(path: Path, frames: int):
    rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    unique = sorted({float(r[0]) for r in rows})
    for start in range(0, len(unique) - frames + 1, frames):
        keep = set(unique[start:start + frames])
        last8 = set(unique[start + frames - 8:start + frames])
        piece = [r for r in rows if float(r[0]) in keep]
        seen = Counter(r[1] for r in piece if float(r[0]) in last8)
        if any(n == 8 for n in seen.values()):
            yield start, piece


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", type=Path)
    ap.add_argument("--frames", type=int, default=60, help="unique frames per file")
    ap.add_argument("--data", type=Path, default=REPO / "data" / "eth_ucy")
    args = ap.parse_args(argv)
    count = 0
    for source in sorted(args.data.glob("*/test/*.txt")):
        folder = args.out / source.stem
        folder.mkdir(parents=True, exist_ok=True)
        for start, piece in pieces(source, args.frames):
            (folder / f"{source.stem}_{start:05d}.txt").write_text("\n".join("\t".join(r) for r in piece) + "\n")
            count += 1
    print(f"{count} files under {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
