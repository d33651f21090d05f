"""Are two preprocessing outputs the same? Every HDF5 file under A is compared with the file of the same
relative path under B: the same groups, and every dataset (dtype, shape, bits) and attribute value
equal; timing attributes (wall seconds, ``deltaflow.data.schema.ATTR_SSL_SECONDS``) are not compared.

    python benchmarks/same_outputs.py A B      # folders (e.g. preprocess_speed.py --keep's old/ and new/) or files
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

TIMING_ATTRS = ("ssl_label_seconds",)


def _equal(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if a.dtype.kind in "fc":       # bitwise: NaN equals NaN, −0.0 differs from 0.0
        return a.tobytes() == b.tobytes()
    return bool(np.array_equal(a, b))


def _attrs(name: str, a, b) -> list[str]:
    diffs = []
    for k in sorted(set(a.attrs) | set(b.attrs)):
        if k in TIMING_ATTRS:
            continue
        if k not in a.attrs or k not in b.attrs:
            diffs.append(f"{name}: attribute {k} only in {'B' if k not in a.attrs else 'A'}")
        elif not _equal(a.attrs[k], b.attrs[k]):
            diffs.append(f"{name}: attribute {k}: {a.attrs[k]!r} vs {b.attrs[k]!r}")
    return diffs


def compare_files(fa: Path, fb: Path) -> tuple[list[str], int]:
    """(differences, datasets compared) of two HDF5 files."""
    import h5py

    diffs, count = [], 0
    with h5py.File(fa, "r") as a, h5py.File(fb, "r") as b:
        diffs += _attrs("/", a, b)
        names_a, names_b = [], []
        a.visit(names_a.append)
        b.visit(names_b.append)
        for n in sorted(set(names_a) ^ set(names_b)):
            diffs.append(f"/{n} only in {'A' if n in names_a else 'B'}")
        for n in sorted(set(names_a) & set(names_b)):
            oa, ob = a[n], b[n]
            diffs += _attrs(f"/{n}", oa, ob)
            if isinstance(oa, h5py.Dataset):
                count += 1
                if not isinstance(ob, h5py.Dataset) or not _equal(oa[()], ob[()]):
                    diffs.append(f"/{n}: values differ")
    return diffs, count


def compare(a: Path, b: Path) -> tuple[list[str], int, int]:
    """(differences, files, datasets) of two files or of two folders of .h5 files."""
    if a.is_file():
        d, n = compare_files(a, b)
        return d, 1, n
    files_a = {p.relative_to(a) for p in a.rglob("*.h5")}
    files_b = {p.relative_to(b) for p in b.rglob("*.h5")}
    diffs = [f"{p} only in {'A' if p in files_a else 'B'}" for p in sorted(files_a ^ files_b)]
    datasets = 0
    for rel in sorted(files_a & files_b):
        d, n = compare_files(a / rel, b / rel)
        diffs += [f"{rel}: {x}" for x in d]
        datasets += n
    return diffs, len(files_a & files_b), datasets


def main() -> int:
    if len(sys.argv) != 3:
        print(__doc__.strip().splitlines()[-1].strip(), file=sys.stderr)
        return 2
    diffs, files, datasets = compare(Path(sys.argv[1]), Path(sys.argv[2]))
    for d in diffs[:20]:
        print(d)
    print(f"{files} files, {datasets} datasets compared: " + ("identical" if not diffs else f"{len(diffs)} differences"))
    return 1 if diffs or not files else 0


if __name__ == "__main__":
    sys.exit(main())
