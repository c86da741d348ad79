"""SE(3) maths for tracking: exp/log maps, quaternions, inverses and the constant-velocity motion model.

Conventions: a twist is xi = (rho, phi) [6] with translation part rho first and rotation vector phi last;
exp(xi) = [[R(phi), V(phi) rho], [0, 1]]. Quaternions are (w, x, y, z). Poses are 4x4 matrices; every function
works in the dtype it is given (use float64 for accumulated poses) and is differentiable with torch autograd,
including at xi = 0 (Taylor expansions below SMALL_ANGLE).
"""

from __future__ import annotations

import torch
from torch import Tensor

# Below this rotation angle (radians) the exact formulas lose precision; their series are used instead.
SMALL_ANGLE = 1e-4


def skew(v: Tensor) -> Tensor:  # [3] -> [3, 3]
    zero = v.new_zeros(())
    return torch.stack(
        [
            torch.stack([zero, -v[2], v[1]]),
            torch.stack([v[2], zero, -v[0]]),
            torch.stack([-v[1], v[0], zero]),
        ]
    )


def _so3_coefficients(phi: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(A, B, C) with R = I + A K + B K^2 and V = I + B K + C K^2, K = skew(phi), safely near 0."""
    theta2 = (phi * phi).sum()
    small = theta2 < SMALL_ANGLE**2
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(theta2_safe)
    a_exact = torch.sin(theta) / theta
    b_exact = (1.0 - torch.cos(theta)) / theta2_safe
    c_exact = (theta - torch.sin(theta)) / (theta2_safe * theta)
    a = torch.where(small, 1.0 - theta2 / 6.0, a_exact)
    b = torch.where(small, 0.5 - theta2 / 24.0, b_exact)
    c = torch.where(small, 1.0 / 6.0 - theta2 / 120.0, c_exact)
    return a, b, c


def so3_exp(phi: Tensor) -> Tensor:  # [3] rotation vector -> [3, 3]
    a, b, _ = _so3_coefficients(phi)
    k = skew(phi)
    return torch.eye(3, dtype=phi.dtype, device=phi.device) + a * k + b * (k @ k)


def so3_log(rotation: Tensor) -> Tensor:  # [3, 3] -> [3] rotation vector, angle in [0, pi]
    """Inverse of so3_exp, through the quaternion (stable at 0 and near pi)."""
    q = rotmat_to_quat(rotation)
    w, xyz = q[0], q[1:]
    norm = torch.linalg.norm(xyz)
    angle = 2.0 * torch.atan2(norm, w)
    small = norm < SMALL_ANGLE
    scale = torch.where(small, 2.0 / w, angle / torch.where(small, torch.ones_like(norm), norm))
    return scale * xyz


def se3_exp(xi: Tensor) -> Tensor:  # [6] (rho, phi) -> [4, 4]
    rho, phi = xi[:3], xi[3:]
    a, b, c = _so3_coefficients(phi)
    k = skew(phi)
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device)
    k2 = k @ k
    rotation = eye + a * k + b * k2
    translation = (eye + b * k + c * k2) @ rho
    top = torch.cat([rotation, translation[:, None]], dim=1)
    bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=xi.dtype, device=xi.device)
    return torch.cat([top, bottom], dim=0)


def point_twist_jacobian(points: Tensor) -> Tensor:  # [N, 3] -> [N, 3, 6]
    """d (exp(xi) p) / d xi at xi = 0 for the twist xi = (rho, phi) of `se3_exp` applied on the left:
    [I | -[p]x], since exp(xi) p = p + rho + phi x p to first order."""
    x, y, z = points.unbind(1)
    zero, one = torch.zeros_like(x), torch.ones_like(x)
    rows = (
        (one, zero, zero, zero, z, -y),
        (zero, one, zero, -z, zero, x),
        (zero, zero, one, y, -x, zero),
    )
    return torch.stack([torch.stack(row, dim=1) for row in rows], dim=1)


def se3_log(pose: Tensor) -> Tensor:  # [4, 4] -> [6] (rho, phi)
    phi = so3_log(pose[:3, :3])
    _, b, c = _so3_coefficients(phi)
    k = skew(phi)
    eye = torch.eye(3, dtype=pose.dtype, device=pose.device)
    v = eye + b * k + c * (k @ k)
    rho = torch.linalg.solve(v, pose[:3, 3])
    return torch.cat([rho, phi])


def quat_to_rotmat(q: Tensor) -> Tensor:  # [4] (w, x, y, z), any norm > 0 -> [3, 3]
    w, x, y, z = q / torch.linalg.norm(q)
    return torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
            torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
            torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
        ]
    )


def rotmat_to_quat(rotation: Tensor) -> Tensor:  # [3, 3] -> [4] unit (w, x, y, z) with w >= 0
    """Shepperd's method: branch on the largest of (trace, diagonal) so no square root sees a tiny value."""
    m = rotation
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    candidates = torch.stack([trace, m[0, 0], m[1, 1], m[2, 2]])
    branch = int(torch.argmax(candidates))
    if branch == 0:
        s = 2.0 * torch.sqrt(torch.clamp(1.0 + trace, min=1e-12))
        q = torch.stack([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    elif branch == 1:
        s = 2.0 * torch.sqrt(torch.clamp(1.0 + m[0, 0] - m[1, 1] - m[2, 2], min=1e-12))
        q = torch.stack([(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s])
    elif branch == 2:
        s = 2.0 * torch.sqrt(torch.clamp(1.0 - m[0, 0] + m[1, 1] - m[2, 2], min=1e-12))
        q = torch.stack([(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s])
    else:
        s = 2.0 * torch.sqrt(torch.clamp(1.0 - m[0, 0] - m[1, 1] + m[2, 2], min=1e-12))
        q = torch.stack([(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s])
    q = q / torch.linalg.norm(q)
    return torch.where(q[0] < 0, -q, q)


def invert_pose(pose: Tensor) -> Tensor:  # [4, 4] rigid -> [4, 4]
    rotation_t = pose[:3, :3].T
    top = torch.cat([rotation_t, -(rotation_t @ pose[:3, 3])[:, None]], dim=1)
    return torch.cat([top, pose[3:]], dim=0)


def orthonormalize(pose: Tensor) -> Tensor:  # [4, 4] -> [4, 4] with the nearest rotation (SVD)
    """Removes the drift that products of many float poses accumulate."""
    u, _, vh = torch.linalg.svd(pose[:3, :3])
    rotation = u @ vh
    if torch.det(rotation) < 0:
        rotation = u @ torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=pose.dtype, device=pose.device)) @ vh
    out = pose.clone()
    out[:3, :3] = rotation
    return out


def constant_velocity(previous: Tensor, before_previous: Tensor | None) -> Tensor:  # c2w [4, 4] each
    """The next camera-to-world pose if the last relative motion repeats: T_prev (T_before^-1 T_prev).

    With only one previous pose the camera is assumed to stand still.
    """
    if before_previous is None:
        return previous.clone()
    motion = invert_pose(before_previous) @ previous
    return orthonormalize(previous @ motion)


def pose_distance(a: Tensor, b: Tensor) -> tuple[float, float]:  # [4, 4] each -> (metres, radians)
    """Translation distance and rotation angle between two poses."""
    relative = invert_pose(a) @ b
    angle = torch.linalg.norm(so3_log(relative[:3, :3]))
    return float(torch.linalg.norm(relative[:3, 3])), float(angle)
