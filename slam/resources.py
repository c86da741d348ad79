"""Locate shipped SLAM presets (`configs/*.yaml`), and check what a run needs of the machine before it
starts (device, renderer backend, memory for the resolution).

In a source checkout or editable install they live at the top of the repository; a wheel carries them
inside the package under `_shipped/configs` (see `pyproject.toml`).
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from slam.render import BackendUnavailableError, resolve_backend
from treegen.errors import TreegenError

_PACKAGE_DIR = Path(__file__).resolve().parent


def configs_dir() -> Path:
    """Folder of the shipped presets (`synthetic.yaml`, `replica.yaml`, `replica_full.yaml`, ...)."""
    for candidate in (_PACKAGE_DIR / "_shipped" / "configs", _PACKAGE_DIR.parent / "configs"):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"shipped folder 'configs' not found next to the slam package ({_PACKAGE_DIR})")


def preset_names() -> list[str]:
    """Names accepted by `slam run --config NAME` (file names without `.yaml`)."""
    return sorted(path.stem for path in configs_dir().glob("*.yaml"))


# ----- preflight: what a run needs before its long work starts ---------------------------------------------
MIN_SIDE = 16
"""Smallest processing width and height: SSIM's 11-pixel window must fit with a margin."""
BYTES_PER_PIXEL = 4096
"""Lower bound of a run's memory per processing pixel: images, keyframes, renders, gradients and the tracking
Jacobian."""
BYTES_PER_GAUSSIAN = 512
"""A Gaussian's parameters, semantic code, gradients and Adam moments."""
GAUSSIANS_PER_PIXEL = 2
"""The map size assumed without `max_gaussians`: two Gaussians per processing pixel."""


class PreflightError(TreegenError):
    """A run that cannot succeed on this machine, found before any long work (device, memory, resolution)."""


def check_device(device: str) -> None:
    """A CUDA `device` ("cuda", "cuda:N"; SlamConfig checked the form) exists on this machine."""
    if not device.startswith("cuda"):
        return
    if not torch.cuda.is_available():
        raise PreflightError(
            f"--device {device}: CUDA is not available on this machine (torch {torch.__version__})"
        )
    count = torch.cuda.device_count()
    index = int(device.partition(":")[2] or 0)
    if index >= count:
        raise PreflightError(
            f"--device {device}: this machine has {count} CUDA device(s), cuda:0..cuda:{count - 1}"
        )


def check_backend(backend: str, device: str) -> None:
    """The renderer `backend` runs on `device` here (gsplat needs CUDA and the gsplat package)."""
    try:
        resolve_backend(backend, device)
    except BackendUnavailableError as exc:
        raise PreflightError(f"--backend {backend}: {exc}") from None


def check_resolution(width: int, height: int, max_gaussians: int | None, device: str = "cpu") -> None:
    """Refuse a processing resolution below MIN_SIDE, or one whose estimated memory (BYTES_PER_PIXEL per
    pixel plus the map: `max_gaussians`, else GAUSSIANS_PER_PIXEL per pixel, of BYTES_PER_GAUSSIAN each)
    exceeds the memory available on `device`, with the numbers."""
    if width < MIN_SIDE or height < MIN_SIDE:
        raise PreflightError(
            f"resolution {width}x{height} is too small: width and height must be at least {MIN_SIDE} pixels"
        )
    pixels = width * height
    gaussians = max_gaussians if max_gaussians is not None else GAUSSIANS_PER_PIXEL * pixels
    needed = pixels * BYTES_PER_PIXEL + gaussians * BYTES_PER_GAUSSIAN
    available = available_memory(device)
    if available is not None and needed > available:
        raise PreflightError(
            f"resolution {width}x{height} needs about {needed / 1e9:.1f} GB ({pixels} pixels x "
            f"{BYTES_PER_PIXEL} B + {gaussians} Gaussians x {BYTES_PER_GAUSSIAN} B), {device} has "
            f"{available / 1e9:.1f} GB available; choose a smaller --resolution (or max_gaussians)"
        )


def available_memory(device: str) -> int | None:
    """Free bytes on `device` (RAM for cpu: MemAvailable, else physical memory); None when unknown."""
    if device.startswith("cuda"):
        return torch.cuda.mem_get_info(torch.device(device))[0]
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None
