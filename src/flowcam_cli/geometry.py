"""Geometry core: rigid and similarity transforms, rotations, pinhole cameras, Procrustes.

Pure torch, no I/O. Every function follows its inputs' dtype and device. One module, longer
than most, because it is where the conventions below are pinned (and `test_geometry.py` pins
them): splitting it would spread them.

Conventions (the project's, as the README's Outputs state them for the files):

- Transforms are homogeneous ``(..., 4, 4)`` matrices named by direction: ``world_from_cam``
  (camera-to-world, our canonical), ``cam_from_world`` (what COLMAP stores), ``cam0_from_cam1``.
  Composition reads right to left: ``compose(a_from_b, b_from_c) -> a_from_c``.
  A Sim(3) matrix carries its scale in the 3x3 block (``s R``).
- Camera axes are OpenCV: x right, y down, z forward. ``opengl_from_opencv`` is the only bridge.
- Pixel (row i, col j) has its centre at (x, y) = (j + 0.5, i + 0.5); intrinsics are in pixels
  of a stated image size. Depth is z-depth, never distance along the ray.
- Quaternions are unit 4-vectors, either ``wxyz`` (COLMAP files) or ``xyzw`` (TUM, pycolmap);
  conversions from rotations return the canonical sign w >= 0.
- Shapes use the vocabulary ``frame``, ``pair``, ``point``, ``height``, ``width``, ``xyz=3``;
  ``...`` is any number of batch dims, broadcast where stated.
- Bad inputs raise ``GeometryError``; solves that may legitimately degenerate can return a
  validity flag instead.
"""

from __future__ import annotations

import torch
from torch import Tensor

from flowcam_cli.errors import GeometryError

__all__ = [
    "make_transform", "compose", "invert", "invert_sim3", "transform_points",
    "transform_directions", "relative", "camera_centers",
    "rotation_from_quat_wxyz", "quat_wxyz_from_rotation", "rotation_from_quat_xyzw",
    "quat_xyzw_from_rotation", "rotation_from_axis_angle", "axis_angle_from_rotation",
    "rotation_angle", "slerp", "orthonormalize", "interpolate_path",
    "opengl_from_opencv", "opencv_from_opengl",
    "intrinsics_matrix", "scale_intrinsics", "pixel_grid", "unproject_depth",
    "project_points", "pose_induced_flow",
    "weighted_procrustes", "umeyama", "chain_relative", "sim3_from_shared_frames", "apply_sim3",
]


def _check_trailing(name: str, x: Tensor, trailing: tuple[int, ...]) -> None:
    if not isinstance(x, Tensor):
        raise GeometryError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    n = len(trailing)
    if x.dim() < n or tuple(x.shape[x.dim() - n:]) != trailing:
        want = ", ".join(["..."] + [str(d) for d in trailing])
        raise GeometryError(f"{name} must have shape ({want}), got {tuple(x.shape)}")


def _safe_norm(v: Tensor) -> Tensor:
    """Euclidean norm over the last dim whose gradient is 0 (not NaN) at v = 0."""
    sq = (v * v).sum(-1)
    positive = sq > 0
    return torch.where(positive, torch.sqrt(torch.where(positive, sq, torch.ones_like(sq))), 0.0)


def _eye(n: int, like: Tensor) -> Tensor:
    return torch.eye(n, dtype=like.dtype, device=like.device)


# --------------------------------------------------------------------------------------------
# Transforms


def make_transform(rotation: Tensor, translation: Tensor) -> Tensor:
    """(..., 3, 3) rotation (or s R) and (..., 3) translation -> (..., 4, 4); dims broadcast."""
    _check_trailing("rotation", rotation, (3, 3))
    _check_trailing("translation", translation, (3,))
    # the broadcast batch shape (not torch.broadcast_shapes: its first call imports sympy)
    batch = (rotation[..., 0, 0] + translation[..., 0]).shape
    top = torch.cat([rotation.expand(*batch, 3, 3), translation.expand(*batch, 3)[..., None]], -1)
    bottom = torch.zeros(*batch, 1, 4, dtype=top.dtype, device=top.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], -2)


def compose(a_from_b: Tensor, b_from_c: Tensor) -> Tensor:
    """a_from_b (..., 4, 4) after b_from_c (..., 4, 4) -> a_from_c (..., 4, 4)."""
    _check_trailing("a_from_b", a_from_b, (4, 4))
    _check_trailing("b_from_c", b_from_c, (4, 4))
    return a_from_b @ b_from_c


def invert(a_from_b: Tensor) -> Tensor:
    """Closed-form inverse of a rigid (..., 4, 4) transform -> b_from_a."""
    _check_trailing("a_from_b", a_from_b, (4, 4))
    rot_t = a_from_b[..., :3, :3].transpose(-1, -2)
    return make_transform(rot_t, -(rot_t @ a_from_b[..., :3, 3:])[..., 0])


def _sim3_scale(a_from_b: Tensor) -> Tensor:
    """Scale s of a Sim(3) block s R, shape (...): the RMS column norm."""
    return torch.sqrt((a_from_b[..., :3, :3] ** 2).sum((-1, -2)) / 3)


def invert_sim3(a_from_b: Tensor) -> Tensor:
    """Inverse of a Sim(3) (..., 4, 4) with block s R: block R^T / s, translation -R^T t / s."""
    _check_trailing("a_from_b", a_from_b, (4, 4))
    s = _sim3_scale(a_from_b)[..., None, None]
    inv_block = a_from_b[..., :3, :3].transpose(-1, -2) / s**2
    return make_transform(inv_block, -(inv_block @ a_from_b[..., :3, 3:])[..., 0])


def transform_points(a_from_b: Tensor, points_b: Tensor) -> Tensor:
    """a_from_b (..., 4, 4) applied to points_b (..., point, 3) -> points_a (..., point, 3).

    The leading dims of the transform broadcast against those of the points (excluding point).
    """
    _check_trailing("a_from_b", a_from_b, (4, 4))
    _check_trailing("points_b", points_b, (3,))
    return points_b @ a_from_b[..., :3, :3].transpose(-1, -2) + a_from_b[..., None, :3, 3]


def transform_directions(a_from_b: Tensor, directions_b: Tensor) -> Tensor:
    """Like `transform_points` but without the translation: (..., point, 3) -> (..., point, 3)."""
    _check_trailing("a_from_b", a_from_b, (4, 4))
    _check_trailing("directions_b", directions_b, (3,))
    return directions_b @ a_from_b[..., :3, :3].transpose(-1, -2)


def relative(world_from_cam0: Tensor, world_from_cam1: Tensor) -> Tensor:
    """Two rigid (..., 4, 4) camera-to-world transforms -> cam0_from_cam1 (..., 4, 4)."""
    return compose(invert(world_from_cam0), world_from_cam1)


def camera_centers(world_from_cam: Tensor) -> Tensor:
    """Camera centres in world coordinates: (..., 4, 4) -> (..., 3)."""
    _check_trailing("world_from_cam", world_from_cam, (4, 4))
    return world_from_cam[..., :3, 3]


# --------------------------------------------------------------------------------------------
# Rotations


def rotation_from_quat_wxyz(quat_wxyz: Tensor) -> Tensor:
    """Quaternion (..., 4) in w, x, y, z order (normalised here) -> rotation (..., 3, 3)."""
    _check_trailing("quat_wxyz", quat_wxyz, (4,))
    norm = quat_wxyz.norm(dim=-1, keepdim=True)
    if bool((norm <= torch.finfo(quat_wxyz.dtype).tiny).any()):
        raise GeometryError("a quaternion of zero norm has no rotation; check the input file")
    w, x, y, z = (quat_wxyz / norm).unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], -1).unflatten(-1, (3, 3))


def quat_wxyz_from_rotation(rotation: Tensor) -> Tensor:
    """Rotation (..., 3, 3) -> unit quaternion (..., 4) in w, x, y, z order with w >= 0.

    Branchless Shepperd: of the four algebraically equal formulas, each row uses the one
    that divides by the largest of |w|, |x|, |y|, |z|, so it is accurate for all angles.
    """
    _check_trailing("rotation", rotation, (3, 3))
    m = rotation
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # 4 * (w^2, x^2, y^2, z^2)
    four_sq = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22,
                           1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    m_t = m.transpose(-1, -2)
    diff, total = m - m_t, m + m_t
    d21, d02, d10 = diff[..., 2, 1], diff[..., 0, 2], diff[..., 1, 0]
    s10, s02, s21 = total[..., 1, 0], total[..., 0, 2], total[..., 2, 1]
    # Row k is 4 q_k * q for q_k = w, x, y, z.
    candidates = torch.stack([
        torch.stack([four_sq[..., 0], d21, d02, d10], -1),
        torch.stack([d21, four_sq[..., 1], s10, s02], -1),
        torch.stack([d02, s10, four_sq[..., 2], s21], -1),
        torch.stack([d10, s02, s21, four_sq[..., 3]], -1),
    ], -2)
    best = four_sq.argmax(-1)[..., None, None].expand(*four_sq.shape[:-1], 1, 4)
    q = candidates.gather(-2, best)[..., 0, :]
    q = q / q.norm(dim=-1, keepdim=True)  # the best row has norm 4 |q_k| >= 2
    return torch.where(q[..., :1] < 0, -q, q)


def rotation_from_quat_xyzw(quat_xyzw: Tensor) -> Tensor:
    """Quaternion (..., 4) in x, y, z, w order (TUM, pycolmap) -> rotation (..., 3, 3)."""
    _check_trailing("quat_xyzw", quat_xyzw, (4,))
    return rotation_from_quat_wxyz(quat_xyzw.roll(1, -1))


def quat_xyzw_from_rotation(rotation: Tensor) -> Tensor:
    """Rotation (..., 3, 3) -> unit quaternion (..., 4) in x, y, z, w order with w >= 0."""
    return quat_wxyz_from_rotation(rotation).roll(-1, -1)


def rotation_from_axis_angle(axis_angle: Tensor) -> Tensor:
    """Rotation vector (..., 3) (axis times angle in radians) -> rotation (..., 3, 3).

    Rodrigues R = I + a K + b K^2 with a = sin(t)/t, b = (1 - cos t)/t^2, the latter written
    as 2 sin^2(t/2)/t^2 (no cancellation), both by Taylor series for t^2 < 1e-4.
    """
    _check_trailing("axis_angle", axis_angle, (3,))
    theta_sq = (axis_angle * axis_angle).sum(-1)
    small = theta_sq < 1e-4
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta_sq), theta_sq))
    a = torch.where(small, 1 - theta_sq / 6 + theta_sq**2 / 120, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta_sq / 24 + theta_sq**2 / 720,
                    2 * torch.sin(theta / 2) ** 2 / torch.where(small, 1.0, theta_sq))
    x, y, z = axis_angle.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).unflatten(-1, (3, 3))
    return _eye(3, axis_angle) + a[..., None, None] * k + b[..., None, None] * (k @ k)


def axis_angle_from_rotation(rotation: Tensor) -> Tensor:
    """Rotation (..., 3, 3) -> rotation vector (..., 3) with angle in [0, pi].

    Through the canonical quaternion (w >= 0): angle = 2 atan2(|v|, w), which stays accurate
    near 0 and near pi (at exactly pi the sign of the axis is arbitrary).
    """
    q = quat_wxyz_from_rotation(rotation)
    w, v = q[..., 0], q[..., 1:]
    n = _safe_norm(v)
    small = n < 1e-6  # then w ~ 1 and atan2(n, w) / n = (1 - n^2 / (3 w^2)) / w
    ratio = torch.where(small, (1 - n**2 / (3 * w**2)) / w,
                        torch.atan2(n, w) / torch.where(small, 1.0, n))
    return 2 * ratio[..., None] * v


def rotation_angle(rotation: Tensor) -> Tensor:
    """Angle in radians, in [0, pi], of rotations (..., 3, 3) -> (...); accurate at 0 and pi."""
    _check_trailing("rotation", rotation, (3, 3))
    m = rotation
    skew = torch.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                        m[..., 1, 0] - m[..., 0, 1]], -1)
    cos = (m.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return torch.atan2(_safe_norm(skew) / 2, cos)


def slerp(q0_wxyz: Tensor, q1_wxyz: Tensor, t: Tensor | float) -> Tensor:
    """Spherical interpolation of unit quaternions (..., 4) along the shorter arc.

    t (...) broadcasts with the quaternions' leading dims; t = 0 gives q0 and t = 1 gives q1
    or -q1 (the same rotation). Result (..., 4), not sign-canonicalised.
    """
    _check_trailing("q0_wxyz", q0_wxyz, (4,))
    _check_trailing("q1_wxyz", q1_wxyz, (4,))
    t = torch.as_tensor(t, dtype=q0_wxyz.dtype, device=q0_wxyz.device)[..., None]
    q1 = torch.where((q0_wxyz * q1_wxyz).sum(-1, keepdim=True) < 0, -q1_wxyz, q1_wxyz)
    # half the arc between them: omega = 2 atan2(|q1 - q0|, |q1 + q0|), stable at omega = 0
    omega = 2 * torch.atan2(_safe_norm(q1 - q0_wxyz), _safe_norm(q1 + q0_wxyz))[..., None]
    small = omega < 1e-6
    sin_omega = torch.where(small, 1.0, torch.sin(omega))
    w0 = torch.where(small, 1 - t, torch.sin((1 - t) * omega) / sin_omega)
    w1 = torch.where(small, t, torch.sin(t * omega) / sin_omega)
    q = w0 * q0_wxyz + w1 * q1
    return q / q.norm(dim=-1, keepdim=True)


class _SpecialPolar(torch.autograd.Function):
    """R = U diag(1, 1, det(U V^T)) V^T for M = U S V^T: the rotation maximising tr(R^T M).

    Backward in closed form. With S' = S D and V' = V D (D the sign fix), dR = U W V'^T with
    W skew, W_ij = (X_ij - X_ji) / (s'_i + s'_j) and X = U^T dM V'. The denominators vanish only
    when the rotation is not unique (rank < 2, or a reflection with s_2 = s_3); those terms are
    dropped. Repeated singular values, which make the generic SVD backward NaN, are harmless.
    """

    @staticmethod
    def forward(ctx, m: Tensor) -> Tensor:
        u, s, vt = torch.linalg.svd(m)
        d = torch.linalg.det(u @ vt).sign()
        ones = torch.ones_like(d)
        fix = torch.stack([ones, ones, d], -1)
        v_fixed_t = fix[..., :, None] * vt  # V'^T = D V^T
        ctx.save_for_backward(u, s * fix, v_fixed_t)
        return u @ v_fixed_t

    @staticmethod
    def backward(ctx, grad_r: Tensor) -> Tensor:
        u, s_fixed, v_fixed_t = ctx.saved_tensors
        a = u.transpose(-1, -2) @ grad_r @ v_fixed_t.transpose(-1, -2)
        denom = s_fixed[..., :, None] + s_fixed[..., None, :]
        scale = s_fixed.abs().amax(-1)[..., None, None]
        tiny = 1e3 * torch.finfo(denom.dtype).eps * scale + torch.finfo(denom.dtype).tiny
        denom = torch.where(denom.abs() > tiny, denom, torch.inf)
        grad_x = (a - a.transpose(-1, -2)) / denom
        return u @ grad_x @ v_fixed_t


def _nearest_rotation(m: Tensor) -> Tensor:
    """Rotation closest (Frobenius) to m (..., 3, 3); the SVD runs in float64."""
    return _SpecialPolar.apply(m.to(torch.float64)).to(m.dtype)


def orthonormalize(rotation: Tensor) -> Tensor:
    """Nearest rotation (Frobenius, det +1) to a near-rotation (..., 3, 3), via SVD."""
    _check_trailing("rotation", rotation, (3, 3))
    return _nearest_rotation(rotation)


def interpolate_path(world_from_cam: Tensor, times: Tensor) -> Tensor:
    """A smooth camera path through key cameras (frame, 4, 4) sampled at times (k,) -> (k, 4, 4).

    Time i is key camera i, so times lie in [0, frame - 1]. Centres follow a cubic Hermite
    (Catmull-Rom) spline with central-difference tangents (one-sided at the ends, so two keys
    give a straight line at constant speed); orientations follow squad (C1 quaternion spline).
    Integer times reproduce the inputs (to rounding).
    """
    _check_trailing("world_from_cam", world_from_cam, (4, 4))
    n = world_from_cam.shape[0]
    if world_from_cam.dim() != 3 or n < 2:
        raise GeometryError(f"interpolate_path needs (frame >= 2, 4, 4) key cameras, "
                            f"got {tuple(world_from_cam.shape)}")
    times = torch.as_tensor(times, dtype=world_from_cam.dtype, device=world_from_cam.device)
    if times.dim() != 1:
        raise GeometryError(f"times must have shape (k,), got {tuple(times.shape)}")
    if bool(((times < 0) | (times > n - 1) | ~torch.isfinite(times)).any()):
        raise GeometryError(f"times must lie in [0, {n - 1}] (the key cameras' indices)")
    i = times.floor().long().clamp(0, n - 2)
    u = times - i

    # 1. Centres: cubic Hermite basis.
    p = camera_centers(world_from_cam)
    tangent = torch.cat([p[1:2] - p[:1], (p[2:] - p[:-2]) / 2, p[-1:] - p[-2:-1]])
    uc = u[:, None]
    h00, h10 = 2 * uc**3 - 3 * uc**2 + 1, uc**3 - 2 * uc**2 + uc
    h01, h11 = -2 * uc**3 + 3 * uc**2, uc**3 - uc**2
    centre = h00 * p[i] + h10 * tangent[i] + h01 * p[i + 1] + h11 * tangent[i + 1]

    # 2. Orientations: squad with control rotations
    # S_i = R_i Exp(-(Log(R_i^T R_{i+1}) + Log(R_i^T R_{i-1})) / 4), and S = R at the two ends.
    rot = world_from_cam[:, :3, :3]
    control = rot.clone()
    if n > 2:
        step_next = axis_angle_from_rotation(rot[1:-1].transpose(-1, -2) @ rot[2:])
        step_prev = axis_angle_from_rotation(rot[1:-1].transpose(-1, -2) @ rot[:-2])
        control[1:-1] = rot[1:-1] @ rotation_from_axis_angle(-(step_next + step_prev) / 4)
    q, s = quat_wxyz_from_rotation(rot), quat_wxyz_from_rotation(control)
    q_t = slerp(slerp(q[i], q[i + 1], u), slerp(s[i], s[i + 1], u), 2 * u * (1 - u))
    return make_transform(rotation_from_quat_wxyz(q_t), centre)


def opengl_from_opencv(world_from_cam: Tensor) -> Tensor:
    """Switch a camera-to-world (..., 4, 4) between OpenCV and OpenGL camera axes.

    Right-multiplies diag(1, -1, -1, 1): the camera's y and z axes flip (OpenGL: y up, looking
    down -z), the centre stays. The map is its own inverse; `opencv_from_opengl` is an alias.
    """
    _check_trailing("world_from_cam", world_from_cam, (4, 4))
    flip = torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=world_from_cam.dtype,
                        device=world_from_cam.device)
    return world_from_cam * flip


opencv_from_opengl = opengl_from_opencv


# --------------------------------------------------------------------------------------------
# Pinhole cameras


def intrinsics_matrix(fx, fy, cx, cy, *, dtype: torch.dtype | None = None,
                      device: torch.device | str | None = None) -> Tensor:
    """Pinhole K (..., 3, 3) from focal lengths and principal point in pixels.

    Arguments are numbers or tensors of broadcastable shape (...). dtype and device default to
    those of the first tensor argument, else torch's default dtype on the CPU.
    """
    first = next((v for v in (fx, fy, cx, cy) if isinstance(v, Tensor)), None)
    dtype = dtype or (first.dtype if first is not None else torch.get_default_dtype())
    device = device or (first.device if first is not None else None)
    fx, fy, cx, cy = torch.broadcast_tensors(
        *(torch.as_tensor(v, dtype=dtype, device=device) for v in (fx, fy, cx, cy)))
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    return torch.stack([fx, zero, cx, zero, fy, cy, zero, zero, one], -1).unflatten(-1, (3, 3))


def scale_intrinsics(intrinsics: Tensor, from_size: tuple[int, int],
                     to_size: tuple[int, int]) -> Tensor:
    """K (..., 3, 3) at image size from_size (height, width) -> K for a resize to to_size.

    With pixel centres at +0.5 the image spans [0, width] x [0, height], so a resize scales
    x by w1 / w0 and y by h1 / h0: fx, cx (and skew) by the first, fy, cy by the second.
    """
    _check_trailing("intrinsics", intrinsics, (3, 3))
    (h0, w0), (h1, w1) = from_size, to_size
    if min(h0, w0, h1, w1) <= 0:
        raise GeometryError(f"image sizes must be positive, got {from_size} -> {to_size}")
    row_scale = torch.tensor([w1 / w0, h1 / h0, 1.0], dtype=intrinsics.dtype,
                             device=intrinsics.device)
    return intrinsics * row_scale[:, None]


def pixel_grid(height: int, width: int, *, dtype: torch.dtype = torch.float32,
               device: torch.device | str | None = None) -> Tensor:
    """Pixel centres (height, width, 2) as (x, y) = (j + 0.5, i + 0.5)."""
    y = torch.arange(height, dtype=dtype, device=device) + 0.5
    x = torch.arange(width, dtype=dtype, device=device) + 0.5
    grid_y, grid_x = torch.meshgrid(y, x, indexing="ij")
    return torch.stack([grid_x, grid_y], -1)


def unproject_depth(depth: Tensor, intrinsics: Tensor) -> Tensor:
    """Z-depth maps (..., height, width) and K (..., 3, 3) -> camera points (..., height, width, 3).

    The point of pixel centre (x, y) is depth * K^-1 (x, y, 1): its z equals the depth (so depth
    0, our "invalid", gives the camera centre). K's leading dims broadcast with depth's.
    """
    _check_trailing("intrinsics", intrinsics, (3, 3))
    if depth.dim() < 2:
        raise GeometryError(f"depth must have shape (..., height, width), got {tuple(depth.shape)}")
    k = intrinsics[..., None, None, :, :]
    fx, fy, cx, cy, skew = k[..., 0, 0], k[..., 1, 1], k[..., 0, 2], k[..., 1, 2], k[..., 0, 1]
    grid = pixel_grid(*depth.shape[-2:], dtype=depth.dtype, device=depth.device)
    y_n = (grid[..., 1] - cy) / fy
    x_n = (grid[..., 0] - cx - skew * y_n) / fx
    return torch.stack([x_n * depth, y_n * depth, depth], -1)


def project_points(points: Tensor, intrinsics: Tensor, *,
                   min_depth: float = 1e-6) -> tuple[Tensor, Tensor]:
    """Camera points (..., point, 3) and K (..., 3, 3) -> (pixels (..., point, 2), z (..., point)).

    K's leading dims broadcast with the points' (excluding point). Safe division: z is clamped
    to min_depth before dividing, so nothing is inf or NaN. Points with z < min_depth, those at
    or behind the camera (z <= 0) included, get meaningless pixels (typically far outside the
    image, never mirrored through the centre) and zero gradient through z. The returned z is
    the true one: mask with z > 0 (or a margin) before using those pixels.
    """
    _check_trailing("points", points, (3,))
    _check_trailing("intrinsics", intrinsics, (3, 3))
    k = intrinsics[..., None, :, :]
    z = points[..., 2]
    z_safe = z.clamp(min=min_depth)
    x_n, y_n = points[..., 0] / z_safe, points[..., 1] / z_safe
    u = k[..., 0, 0] * x_n + k[..., 0, 1] * y_n + k[..., 0, 2]
    v = k[..., 1, 1] * y_n + k[..., 1, 2]
    return torch.stack([u, v], -1), z


def pose_induced_flow(depth_t1: Tensor, intrinsics: Tensor, camt_from_camt1: Tensor) -> Tensor:
    """Where each pixel of frame t+1 lands in frame t, as flow_px (..., height, width, 2).

    depth_t1 (..., height, width) is frame t+1's z-depth, K (..., 3, 3) is shared by both
    frames, camt_from_camt1 (..., 4, 4). Pixel p of t+1 moves to p + flow in t (FlowCam's
    backward flow). Pixels whose point falls behind camera t: see `project_points`.
    """
    _check_trailing("camt_from_camt1", camt_from_camt1, (4, 4))
    points_t1 = unproject_depth(depth_t1, intrinsics)
    points_t = transform_points(camt_from_camt1[..., None, :, :], points_t1)
    pixels_t, _ = project_points(points_t, intrinsics[..., None, :, :])
    return pixels_t - pixel_grid(*depth_t1.shape[-2:], dtype=depth_t1.dtype, device=depth_t1.device)


# --------------------------------------------------------------------------------------------
# Weighted Procrustes and chaining


def _procrustes_fit(a: Tensor, b: Tensor, w: Tensor, with_scale: bool,
                    usable: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Steps 1-5 of the weighted Procrustes fit, float64, batched over the leading dim.

    Pairs where `usable` is False get harmless stand-ins so that no value or gradient is NaN.
    Returns scale (pair,), rotation (pair, 3, 3), translation (pair, 3) with b ~ s R a + t.
    """
    # 1. Normalised weights and weighted centroids.
    total = w.sum(-1, keepdim=True)
    w = w / torch.where(usable[:, None], total, 1.0)
    mean_a = (w[..., None] * a).sum(-2)
    mean_b = (w[..., None] * b).sum(-2)
    # 2. Centre both point sets.
    a_c, b_c = a - mean_a[:, None], b - mean_b[:, None]
    # 3. Weighted cross-covariance M = sum_i w_i b_i a_i^T.
    m = (w[..., None] * b_c).transpose(-1, -2) @ a_c
    m = torch.where(usable[:, None, None], m, _eye(3, m))
    # 4. Rotation maximising tr(R^T M): SVD with the det-sign fix (never a reflection).
    rot = _SpecialPolar.apply(m)
    # 5. Scale (Umeyama: sum of signed singular values over the variance of a), translation.
    if with_scale:
        var_a = (w * (a_c * a_c).sum(-1)).sum(-1)
        scale = (rot * m).sum((-1, -2)) / torch.where(usable, var_a, 1.0)
    else:
        scale = torch.ones_like(total[:, 0])
    trans = mean_b - scale[:, None] * (rot @ mean_a[..., None])[..., 0]
    return scale, rot, trans


def weighted_procrustes(points_a: Tensor, points_b: Tensor, weights: Tensor, *,
                        with_scale: bool = False, min_total_weight: float = 1e-6,
                        min_points: int = 3, raise_on_degenerate: bool = True,
                        rank_tolerance: float = 1e-10) -> Tensor | tuple[Tensor, Tensor]:
    """Closed-form weighted fit b_from_a (pair, 4, 4) with points_b ~ b_from_a points_a.

    points_a, points_b (pair, point, 3), weights (pair, point) >= 0 (Choy et al. 2020). The
    solve runs in float64 and the result is cast back to the input dtype. with_scale=True
    fits a similarity (Umeyama) and returns Sim(3) matrices with the scale in the 3x3 block.

    A pair is degenerate when its total weight is below min_total_weight, fewer than
    min_points points have positive weight, or its weighted points_a are coincident or
    collinear (second over first singular value of their weighted covariance <= rank_tolerance;
    rank_tolerance=0 accepts collinear points, whose roll about the line is then arbitrary).
    Degenerate pairs raise GeometryError, or with raise_on_degenerate=False give the identity
    and False in the returned validity flags (pair,) bool. Gradients are finite everywhere:
    degenerate pairs get zero gradient, and repeated singular values need no special care.
    """
    _check_trailing("points_a", points_a, (3,))
    if points_a.dim() != 3 or points_b.shape != points_a.shape:
        raise GeometryError(f"points_a and points_b must both have shape (pair, point, 3), "
                            f"got {tuple(points_a.shape)} and {tuple(points_b.shape)}")
    if weights.shape != points_a.shape[:2]:
        raise GeometryError(f"weights must have shape (pair, point) = {tuple(points_a.shape[:2])}, "
                            f"got {tuple(weights.shape)}")
    if bool(((weights < 0) | ~torch.isfinite(weights)).any()):
        raise GeometryError("weights must be finite and >= 0")
    dtype = points_a.dtype
    a, b, w = (x.to(torch.float64) for x in (points_a, points_b, weights))

    # 0. Guards (no gradient): total weight, support, spread and rank of the weighted points_a.
    with torch.no_grad():
        total = w.sum(-1)
        support = (w > 0).sum(-1)
        w_norm = w / total.clamp(min=torch.finfo(torch.float64).tiny)[:, None]
        a_c = a - (w_norm[..., None] * a).sum(-2, keepdim=True)
        sv = torch.linalg.eigvalsh((w_norm[..., None] * a_c).transpose(-1, -2) @ a_c).flip(-1)
        # coincident: RMS spread below ~1e-13 of the RMS distance from the origin (rounding)
        magnitude_sq = (w_norm * (a * a).sum(-1)).sum(-1)
        coincident = sv[:, 0] <= (1e3 * torch.finfo(torch.float64).eps) ** 2 * magnitude_sq
        collinear = sv[:, 1] <= rank_tolerance * sv[:, 0] if rank_tolerance > 0 \
            else torch.zeros_like(coincident)
        low_weight = total < min_total_weight
        few_points = support < min_points
        usable = ~(low_weight | few_points | coincident | collinear)
    if raise_on_degenerate and not bool(usable.all()):
        p = int((~usable).nonzero()[0, 0])
        if low_weight[p]:
            why = (f"total weight {float(total[p]):.3g} is below "
                   f"min_total_weight={min_total_weight:g}")
        elif few_points[p]:
            why = f"only {int(support[p])} points have positive weight (min_points={min_points})"
        else:
            why = (f"its weighted points_a are {'coincident' if coincident[p] else 'collinear'} "
                   f"(covariance eigenvalues {[f'{v:.3g}' for v in sv[p].tolist()]}, "
                   f"rank_tolerance={rank_tolerance:g})")
        raise GeometryError(f"weighted Procrustes: pair {p} is degenerate: {why}",
                            hint="pass raise_on_degenerate=False to get validity flags instead")

    scale, rot, trans = _procrustes_fit(a, b, w, with_scale, usable)
    b_from_a = make_transform(scale[:, None, None] * rot, trans)
    b_from_a = torch.where(usable[:, None, None], b_from_a, _eye(4, b_from_a)).to(dtype)
    if raise_on_degenerate:
        return b_from_a
    return b_from_a, usable


def umeyama(src: Tensor, dst: Tensor, *, with_scale: bool = True) -> tuple[Tensor, Tensor, Tensor]:
    """Least-squares dst ~ scale * R @ src + t for src, dst (point, 3) (Umeyama 1991).

    Returns (scale (), R (3, 3) with det +1, t (3,)). Collinear point sets are allowed (the fit
    is still a least-squares optimum, with the roll about the line arbitrary); fewer than 3
    points or coincident src raise GeometryError.
    """
    _check_trailing("src", src, (3,))
    if src.dim() != 2 or dst.shape != src.shape:
        raise GeometryError(f"src and dst must both have shape (point, 3), "
                            f"got {tuple(src.shape)} and {tuple(dst.shape)}")
    weights = torch.ones(1, src.shape[0], dtype=src.dtype, device=src.device)
    b_from_a, valid = weighted_procrustes(src[None], dst[None], weights, with_scale=with_scale,
                                          raise_on_degenerate=False, rank_tolerance=0.0)
    if not bool(valid[0]):
        raise GeometryError(f"umeyama needs at least 3 points that do not all coincide, "
                            f"got {src.shape[0]} points")
    scale = _sim3_scale(b_from_a[0])
    return scale, b_from_a[0, :3, :3] / scale, b_from_a[0, :3, 3]


def chain_relative(prev_from_next: Tensor) -> Tensor:
    """Compose consecutive relative transforms into a trajectory with frame 0 at the identity.

    prev_from_next (..., pair, 4, 4) with prev_from_next[i] = cam_i_from_cam_{i+1}
    -> world_from_cam (..., pair + 1, 4, 4), world = camera 0.
    """
    _check_trailing("prev_from_next", prev_from_next, (4, 4))
    if prev_from_next.dim() < 3:
        raise GeometryError(f"prev_from_next must have shape (..., pair, 4, 4), "
                            f"got {tuple(prev_from_next.shape)}")
    current = _eye(4, prev_from_next).expand(*prev_from_next.shape[:-3], 4, 4)
    chain = [current]
    for step in prev_from_next.unbind(-3):
        current = current @ step
        chain.append(current)
    return torch.stack(chain, -3)


def sim3_from_shared_frames(world_a_from_cam: Tensor, world_b_from_cam: Tensor) -> Tensor:
    """Sim(3) a_from_b (4, 4) mapping window b onto window a from k >= 2 frames both contain.

    world_a_from_cam, world_b_from_cam (k, 4, 4) are the same k cameras in each window.
    Rotation: chordal mean of R_a_i R_b_i^T. Scale: the ratio of the camera centres' spreads
    about their centroids (for k = 2, of the distances between the two centres). Translation:
    maps the centroid of b's centres onto a's. GeometryError if the shared centres coincide.
    """
    _check_trailing("world_a_from_cam", world_a_from_cam, (4, 4))
    if world_a_from_cam.dim() != 3 or world_b_from_cam.shape != world_a_from_cam.shape \
            or world_a_from_cam.shape[0] < 2:
        raise GeometryError(f"need two (k >= 2, 4, 4) stacks of the shared cameras, got "
                            f"{tuple(world_a_from_cam.shape)} and {tuple(world_b_from_cam.shape)}")
    rot = _nearest_rotation((world_a_from_cam[:, :3, :3]
                             @ world_b_from_cam[:, :3, :3].transpose(-1, -2)).sum(0))
    centres_a, centres_b = camera_centers(world_a_from_cam), camera_centers(world_b_from_cam)
    mean_a, mean_b = centres_a.mean(0), centres_b.mean(0)
    spread_a, spread_b = (centres_a - mean_a).norm(), (centres_b - mean_b).norm()
    eps = 100 * torch.finfo(centres_a.dtype).eps
    for name, spread, mean in (("b", spread_b, mean_b), ("a", spread_a, mean_a)):
        if not bool(spread > eps * (1 + mean.norm())):
            raise GeometryError(
                f"the {world_a_from_cam.shape[0]} shared frames' camera centres coincide in "
                f"window {name} (spread {float(spread):.3g}), so the scale between the windows "
                f"is undetermined", hint="share frames with camera motion between them")
    scale = spread_a / spread_b
    return make_transform(scale * rot, mean_a - scale * rot @ mean_b)


def apply_sim3(a_from_b: Tensor, world_b_from_cam: Tensor) -> Tensor:
    """Move cameras (..., 4, 4) from world b to world a with a Sim(3) a_from_b (..., 4, 4).

    Centres map by s R c + t; orientations by R only, so the result stays rigid.
    """
    _check_trailing("a_from_b", a_from_b, (4, 4))
    _check_trailing("world_b_from_cam", world_b_from_cam, (4, 4))
    moved = a_from_b @ world_b_from_cam
    scale = _sim3_scale(a_from_b)[..., None, None]
    return make_transform(moved[..., :3, :3] / scale, moved[..., :3, 3])
