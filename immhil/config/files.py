"""The one lookup of configuration files, for every kind (docs/design.md section 4).

A name is looked up as an existing file path first, then as ``./configs/<kind>/<name>.yaml``
in the current directory (a user's own configuration directory), then in the files shipped
with immhil. The shipped files are the ``configs/`` and ``devices/`` directories of the source
tree, installed inside the package as the data packages ``immhil._configs`` and
``immhil._devices`` (``[tool.setuptools.package-dir]`` in ``pyproject.toml``), so an installed
immhil finds them from any directory.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from immhil.config.schema import _suggest
from immhil.errors import ConfigError

__all__ = [
    "CONFIGS_PACKAGE",
    "DEVICES_PACKAGE",
    "KINDS",
    "available_configs",
    "resolve_config",
    "search_dirs",
    "shipped_dir",
]

CONFIGS_PACKAGE = "immhil._configs"
"""The data package that holds the shipped configuration files (``configs/`` of the source)."""

DEVICES_PACKAGE = "immhil._devices"
"""The data package that holds the device descriptions (``devices/`` of the source)."""

KINDS: tuple[str, ...] = (
    "machines",
    "molds",
    "scenarios",
    "controllers",
    "bus",
    "safety",
    "faults",
)
"""The kinds of configuration files, one directory each under ``configs/``."""


def shipped_dir(package: str) -> Path:
    """The directory of a data package shipped inside immhil.

    Parameters
    ----------
    package
        :data:`CONFIGS_PACKAGE` or :data:`DEVICES_PACKAGE`.

    Returns
    -------
    Path
        The package's directory on the file system (in a source checkout installed with
        ``pip install -e .``, the ``configs/`` or ``devices/`` directory of the checkout).

    Raises
    ------
    ConfigError
        If the package is not installed (an installation from before the files were shipped,
        or a source tree on ``sys.path`` without an installation) or not a directory.
    """
    try:
        root = resources.files(package)
    except ModuleNotFoundError as err:
        raise ConfigError(
            f"the files shipped with immhil are missing (no package {package}): install "
            f"immhil again (pip install ., or pip install -e . in a source checkout)"
        ) from err
    if not isinstance(root, Path) or not root.is_dir():
        raise ConfigError(
            f"the files shipped with immhil (package {package}) are not a directory on the "
            f"file system: {root}; install immhil as files (pip install .), not as an archive"
        )
    return root


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ConfigError(
            f"unknown config kind{_suggest(kind, KINDS)}; known kinds: {', '.join(KINDS)}",
            value=kind,
        )


def search_dirs(kind: str) -> list[Path]:
    """The directories searched for a name of ``kind``, in order.

    ``./configs/<kind>/`` (current directory) first, then ``<kind>/`` of the shipped
    configuration files (:data:`CONFIGS_PACKAGE`); once only if both are the same directory.

    Parameters
    ----------
    kind
        One of :data:`KINDS`.

    Returns
    -------
    list of Path
    """
    _check_kind(kind)
    shipped = shipped_dir(CONFIGS_PACKAGE).resolve() / kind
    local = Path.cwd() / "configs" / kind
    return [local] if local.resolve() == shipped else [local, shipped]


def available_configs(kind: str) -> list[str]:
    """Names (file stems) of the ``*.yaml`` files of ``kind`` in the search directories.

    Parameters
    ----------
    kind
        One of :data:`KINDS`.

    Returns
    -------
    list of str
        Sorted, without duplicates.
    """
    _check_kind(kind)
    names = {p.stem for d in search_dirs(kind) if d.is_dir() for p in d.glob("*.yaml")}
    return sorted(names)


def resolve_config(kind: str, name_or_path: str | Path) -> Path:
    """Find a configuration file.

    An existing file path wins. Otherwise ``<name>.yaml`` is searched in ``./configs/<kind>/``
    (relative to the current directory) and then in ``<kind>/`` of the configuration files
    shipped with immhil (:func:`search_dirs`). A trailing ``.yaml`` on the name is ignored.

    Parameters
    ----------
    kind
        One of :data:`KINDS`.
    name_or_path
        A file path or a bare name such as ``"default"``.

    Returns
    -------
    Path

    Raises
    ------
    ConfigError
        If nothing is found; the message lists the searched places and the available names.
    """
    _check_kind(kind)
    if not isinstance(name_or_path, str | Path) or str(name_or_path) == "":
        raise ConfigError(
            f"a {kind} config must be given as a file path or a name", value=name_or_path
        )
    path = Path(name_or_path)
    if path.is_file():
        return path
    searched = [str(path)]
    if path.parent == Path(".") and path.name not in (".", ".."):
        name = path.stem if path.suffix in (".yaml", ".yml") else path.name
        for d in search_dirs(kind):
            candidate = d / f"{name}.yaml"
            searched.append(str(candidate))
            if candidate.is_file():
                return candidate
    names = available_configs(kind)
    raise ConfigError(
        f"no {kind} config found; searched: {', '.join(searched)}; available {kind}: "
        f"{', '.join(names) if names else '(none)'}{_suggest(path.stem, names)}",
        value=str(name_or_path),
    )
