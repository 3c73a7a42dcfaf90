"""Digests of weight files: one ``SHA256SUMS`` manifest per folder (``sha256sum -c`` format) that every
writer of weights updates and every loader checks, and the one way a weights file is read.

    record_digest("runs/x/policy.pt")          # add/replace its line in runs/x/SHA256SUMS
    digest_problem("runs/x/policy.pt")         # None, or one line naming the file and what is wrong
    read_torch(path, MyError, "detector weights")   # torch.load(weights_only=True) or MyError naming the file
    compare_tensors(state_dict_read, module.state_dict())   # None, or the names / first shape that differ

Shipped folders (``twin/weights``, ``agents/weights``) must list every file (``required=True``); a user's
folder without a manifest is checked for layout, shapes and finiteness only. A digest catches damage,
not a forger who also rewrites the manifest.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

MANIFEST = "SHA256SUMS"


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_manifest(folder: Path) -> dict[str, str]:
    """``folder/SHA256SUMS`` (``sha256sum`` format: ``<hex>  <name>`` a line) as {name: hex}; {} without one."""
    path = folder / MANIFEST
    if not path.is_file():
        return {}
    out = {}
    for line in path.read_text(errors="replace").splitlines():
        digest, _, name = line.partition("  ")
        if name:
            out[name.lstrip("*")] = digest.strip().lower()
    return out


def record_digest(path: str | Path) -> Path:
    """Add or replace ``path``'s entry in the manifest of its folder (created if need be); returns the manifest.
    What every writer of weights calls, so that loading can tell a damaged file."""
    path = Path(path)
    entries = read_manifest(path.parent)
    entries[path.name] = sha256_file(path)
    manifest = path.parent / MANIFEST
    tmp = manifest.with_name(MANIFEST + ".tmp")
    tmp.write_text("".join(f"{d}  {n}\n" for n, d in sorted(entries.items())))
    tmp.replace(manifest)
    return manifest


def digest_problem(path: str | Path, required: bool = False) -> str | None:
    """Why ``path`` fails its folder's manifest (a one-line reason naming it), or None: it matches, or it is not
    listed and not ``required`` (shipped weights are required to be listed)."""
    path = Path(path)
    want = read_manifest(path.parent).get(path.name)
    if want is None:
        return f"{path}: not listed in {path.parent / MANIFEST}" if required else None
    have = sha256_file(path)
    if have != want:
        return (f"{path}: sha256 {have[:16]}... does not match {want[:16]}... in {path.parent / MANIFEST} "
                "(the file was changed or damaged)")
    return None


def read_torch(path: Path, error: type[Exception], what: str):
    """``torch.load(path, weights_only=True)``; a file that does not load raises ``error`` naming it and ``what``
    was expected (not torch's own message, which advises ``weights_only=False``: unpickling arbitrary code)."""
    import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch.load fails in many ways on foreign or damaged bytes; each is this one error
        raise error(f"{path}: not {what} (truncated, damaged or another format; torch: {type(e).__name__})") from None


@dataclass(frozen=True)
class TensorMismatch:
    """How a file's tensors differ from a module's: names missing or unexpected, else the first shape that differs
    as (name, shape in the file or the type of what is there, expected shape)."""

    missing: tuple[str, ...]
    unexpected: tuple[str, ...]
    shape: tuple[str, tuple | str, tuple] | None

    def names(self) -> str:
        return f"missing: {', '.join(self.missing) or '-'}; unexpected: {', '.join(self.unexpected) or '-'}"


def compare_tensors(found: dict, expected: dict) -> TensorMismatch | None:
    """None when ``found`` holds exactly ``expected``'s tensor names (a state dict), each of its shape."""
    missing = tuple(k for k in expected if k not in found)
    unexpected = tuple(str(k) for k in found if k not in expected)
    if missing or unexpected:
        return TensorMismatch(missing, unexpected, None)
    for k, want in expected.items():
        got = found[k]
        shape = tuple(got.shape) if hasattr(got, "shape") and hasattr(got, "dtype") else type(got).__name__
        if shape != tuple(want.shape):
            return TensorMismatch((), (), (k, shape, tuple(want.shape)))
    return None
