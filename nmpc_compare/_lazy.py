"""Names of a package imported when first used (PEP 562), so that importing the package, or
the command line answering ``--help``, does not load numpy, CasADi or scipy.stats."""

from __future__ import annotations

import importlib


def lazy_names(package: str, names: dict, namespace: dict, *, submodules: bool = False):
    """(``__getattr__``, ``__dir__``) for ``package``: ``names`` maps a name to the submodule
    (relative to ``package``) that holds it; a name once imported is kept in ``namespace`` (the
    package's globals). ``submodules``: any other name is looked up as a submodule too
    (``package.kernels``), as after an eager import of them all."""

    def __getattr__(name: str):
        if name in names:
            value = getattr(importlib.import_module(f"{package}.{names[name]}"), name)
        elif submodules and not name.startswith("__"):
            try:
                value = importlib.import_module(f"{package}.{name}")
            except ModuleNotFoundError as exc:
                if exc.name != f"{package}.{name}":          # a dependency the submodule lacks
                    raise
                raise AttributeError(f"module {package!r} has no attribute {name!r}") from None
        else:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        namespace[name] = value
        return value

    def __dir__():
        return sorted(set(namespace) | set(names))

    return __getattr__, __dir__
