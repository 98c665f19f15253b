"""What made a study's runs and report: the package and library versions, the platform, the
study file's hash. Kept in the results' manifest per command, and listed in report.md."""

from __future__ import annotations

import datetime
import functools
import hashlib
import pathlib
import platform
from importlib import metadata

#: The distributions whose versions shape a study's numbers (those missing are left out).
DISTRIBUTIONS = ("nmpc-compare", "numpy", "scipy", "casadi", "filterpy", "numba", "matplotlib", "distributed")


def software() -> dict:
    """{name: version} of Python, the DISTRIBUTIONS installed, the package's own source code
    ("nmpc-compare source", ``source_digest``: its version does not change between commits),
    and the platform."""
    out = {"python": platform.python_version()}
    for name in DISTRIBUTIONS:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            if name == "nmpc-compare":          # run from a checkout that is not installed
                from . import __version__
                out[name] = f"{__version__} (not installed)"
    out["nmpc-compare source"] = source_digest()
    out["platform"] = platform.platform()
    return out


#: The packages whose code makes a study's numbers: this one, its baselines, its experiments.
SOURCE_PACKAGES = ("nmpc_compare", "baselines", "experiments")


@functools.lru_cache(maxsize=1)
def source_digest() -> str:
    """The first 12 hex digits of the SHA-256 of every .py file of SOURCE_PACKAGES next to this
    package (their paths relative to the package and their bytes, in sorted order): the same for
    the same code, in a checkout or installed, and another for any edit. Found beside this
    package's folder, not on sys.path, where a user's own ``experiments`` may come first."""
    digest = hashlib.sha256()
    here = pathlib.Path(__file__).resolve().parent.parent
    for package in SOURCE_PACKAGES:
        root = here / package
        if not (root / "__init__.py").is_file():
            continue
        for path in sorted(root.rglob("*.py")):
            digest.update(f"{package}/{path.relative_to(root).as_posix()}\0".encode())
            digest.update(path.read_bytes())
            digest.update(b"\0")
    return digest.hexdigest()[:12]


def file_sha256(path) -> str | None:
    """The SHA-256 of a file's bytes, or None if it cannot be read."""
    try:
        with open(path, "rb") as fh:
            return hashlib.sha256(fh.read()).hexdigest()
    except OSError:
        return None


def now_utc() -> str:
    """The current time, UTC, to the second (ISO 8601)."""
    return datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0).isoformat()


def source_file(source: str | None) -> str | None:
    """The file a study's ``source`` names: the path of a study file, or the module file of a
    registered experiment; None for a study made in Python."""
    if source is None:
        return None
    try:
        from .study.loading import _registered
        module = _registered().get(source)
    except Exception:
        module = None
    if module is None:
        return source
    import importlib.util
    spec = importlib.util.find_spec(module)
    return None if spec is None else spec.origin


def command_entry(command: str | None, source: str | None) -> dict:
    """One command's line in a manifest's history: what ran, when, with what, on which file
    (its SHA-256: a later edit of the study file shows)."""
    path = source_file(source)
    return {"command": command, "at": now_utc(), "software": software(), "source": source,
            "source_file": path, "source_sha256": None if path is None else file_sha256(path)}
