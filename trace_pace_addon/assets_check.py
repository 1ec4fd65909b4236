"""Integrity of the bundled assets: one manifest, `assets/CHECKSUMS.sha256` (the `sha256sum` format, paths
relative to assets/), and `verify_asset(path)`, which every loader calls before it reads a file. A bundled
file whose SHA-256 differs (a flipped bit still unpickles and moves plans by half a metre) is refused with
one line that names it and says how to restore it. Files outside assets/ (a user's --weights or --policy)
need no checksum.

Covered: the files loaders read (`.pt`, `.npz`, `.json`); READMEs, logs and plots are documentation.
Every step that writes bundled files (`train trace --export`, `train pace --bundle`) calls
`update_checksums(folder)`; after changing a bundled file by hand:

    python -m trace_pace_addon assets --update-checksums      (or --check; or: cd assets && sha256sum -c CHECKSUMS.sha256)
"""
from __future__ import annotations

import argparse
import hashlib
from pathlib import Path
from typing import Optional

from .errors import PipelineError

ASSETS = Path(__file__).resolve().parents[1] / "assets"
MANIFEST = "CHECKSUMS.sha256"
COVERED = (".pt", ".npz", ".json")

_digests: dict[str, tuple[int, int, str]] = {}  # resolved path -> (mtime_ns, size, sha256): hash once per version
_manifests: dict[str, tuple[int, int, dict[str, str]]] = {}


class DamagedAsset(PipelineError):
    """A bundled file that differs from its checksum, or has none."""


def file_digest(path: Path) -> str:
    """SHA-256 of `path`, read again only when its mtime or size changes."""
    path = Path(path).resolve()
    st = path.stat()
    cached = _digests.get(str(path))
    if cached is not None and cached[:2] == (st.st_mtime_ns, st.st_size):
        return cached[2]
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    _digests[str(path)] = (st.st_mtime_ns, st.st_size, h.hexdigest())
    return h.hexdigest()


def read_manifest(root: Optional[Path] = None) -> dict[str, str]:
    """{path relative to `root`: sha256} from root/CHECKSUMS.sha256 ({} when there is none)."""
    path = Path(root or ASSETS).resolve() / MANIFEST
    try:
        st = path.stat()
    except FileNotFoundError:
        return {}
    cached = _manifests.get(str(path))
    if cached is not None and cached[:2] == (st.st_mtime_ns, st.st_size):
        return cached[2]
    entries = {}
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        digest, sep, name = line.partition("  ")
        if not sep or len(digest) != 64 or not name:
            raise DamagedAsset(f"{path}: line {number} is not '<sha256>  <path>'; restore it with "
                               f"`git -C {path.parents[1]} checkout -- assets/{MANIFEST}` or reinstall the extension")
        entries[name] = digest
    _manifests[str(path)] = (st.st_mtime_ns, st.st_size, entries)
    return entries


def bundled_files(folder: Path, recursive: bool = True) -> list[Path]:
    """The covered files in `folder` (and below, if `recursive`), sorted; temporary files of an interrupted
    write are left out."""
    found = Path(folder).rglob("*") if recursive else Path(folder).glob("*")
    return sorted(p for p in found if p.is_file() and p.suffix in COVERED
                  and not p.name.startswith(".") and ".part" not in p.name)


def verify_asset(path, root: Optional[Path] = None) -> None:
    """Raise DamagedAsset if `path` is a bundled file (under `root`, default assets/) whose SHA-256 is not the
    manifest's. A missing file passes: its loader says it is missing and how to make it."""
    root = Path(root or ASSETS).resolve()
    path = Path(path).resolve()
    try:
        rel = path.relative_to(root).as_posix()
    except ValueError:
        return  # the user's own file
    if not path.is_file():
        return
    # build-db and train pace-value write where they are told, so a rebuilt file is recorded by hand
    restore = (f"restore it with `git -C {root.parent} checkout -- {root.name}/{rel}` or reinstall the extension "
               f"(a file you rebuilt on purpose: `python -m trace_pace_addon assets --update-checksums`)")
    expected = read_manifest(root).get(rel)
    if expected is None:
        raise DamagedAsset(f"bundled file {str(path)!r} has no checksum in {root.name}/{MANIFEST}; {restore}")
    if file_digest(path) != expected:
        raise DamagedAsset(f"bundled file {str(path)!r} is damaged (its SHA-256 differs from {root.name}/{MANIFEST}); "
                           f"{restore}")


def update_checksums(folder=None, root: Optional[Path] = None) -> Optional[Path]:
    """Record the covered files directly in `folder` (what a bundle step wrote; the folders below it, other
    bundles, keep their entries, so their damage is not blessed) in the manifest; no `folder`: every file
    under `root`. Returns the manifest, or None when `folder` is outside `root` (a bundle written elsewhere
    is a user's file)."""
    from .result import atomic_output
    root = Path(root or ASSETS).resolve()
    if folder is None:
        entries = {f.relative_to(root).as_posix(): file_digest(f) for f in bundled_files(root)}
    else:
        folder = Path(folder).resolve()
        if folder != root and root not in folder.parents:
            return None
        entries = {name: digest for name, digest in read_manifest(root).items() if (root / name).parent != folder}
        entries.update({f.relative_to(root).as_posix(): file_digest(f) for f in bundled_files(folder, recursive=False)})
    manifest = root / MANIFEST
    with atomic_output(manifest, "checksum manifest") as tmp:
        tmp.write_text("".join(f"{entries[name]}  {name}\n" for name in sorted(entries)), encoding="utf-8")
    return manifest


def check_all(root: Optional[Path] = None) -> list[str]:
    """One line per covered file that is damaged or unlisted. A listed file that is absent is no problem: the
    extension zip leaves out the models the add-on cannot select."""
    root = Path(root or ASSETS).resolve()
    problems = []
    for f in bundled_files(root):
        try:
            verify_asset(f, root)
        except DamagedAsset as e:
            problems.append(str(e))
    return problems


def main(argv: Optional[list[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m trace_pace_addon assets",
                                description="check the bundled assets against assets/CHECKSUMS.sha256, or update it")
    action = p.add_mutually_exclusive_group(required=True)
    action.add_argument("--check", action="store_true", help="verify every bundled file")
    action.add_argument("--update-checksums", action="store_true",
                        help="record the current bundled files (after you changed or retrained one on purpose)")
    args = p.parse_args(argv)
    if args.update_checksums:
        manifest = update_checksums()
        print(f"wrote {manifest} ({len(read_manifest())} files)")
        return 0
    problems = check_all()
    print("\n".join(problems) if problems else f"all {len(bundled_files(ASSETS))} bundled files match {MANIFEST}")
    return 1 if problems else 0
