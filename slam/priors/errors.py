"""Errors of the depth-prior package; every message names the frame, file or config key at fault."""

from __future__ import annotations

from treegen.errors import TreegenError


class DepthPriorError(TreegenError):
    """A depth prior that cannot be opened or read as asked (missing file, wrong size, missing package)."""


class DepthPriorConfigError(DepthPriorError, ValueError):
    """An invalid `DepthPriorConfig` value.

    It is also a ValueError so that `slam.config.from_dict`, which wraps ValueErrors of nested configs in a
    ConfigError with the key path, reports it like every other config mistake (this package cannot import
    slam.config's ConfigError: slam.config imports this package).
    """
