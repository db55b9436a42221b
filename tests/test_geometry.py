"""Tests of flowcam_cli.geometry: identities, round trips, and pinned conventions."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from flowcam_cli import geometry as g
from flowcam_cli.errors import GeometryError

F32, F64 = torch.float32, torch.float64
DTYPES = [F32, F64]
TOL = {F32: 2e-5, F64: 1e-12}  # for O(1) quantities after a few operations
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
FAST = settings(max_examples=40, deadline=None)
seeds = st.integers(0, 2**31 - 1)


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def random_rotation(n: int, gen_: torch.Generator, dtype=F64) -> torch.Tensor:
    q = torch.randn(n, 4, generator=gen_, dtype=F64)
    return g.rotation_from_quat_wxyz(q).to(dtype)


def random_rigid(n: int, gen_: torch.Generator, dtype=F64) -> torch.Tensor:
    return g.make_transform(random_rotation(n, gen_, dtype),
                            torch.randn(n, 3, generator=gen_, dtype=F64).to(dtype) * 3)


def close(a, b, tol):
    return torch.allclose(a, b, rtol=0, atol=tol)


def eye4(n, dtype=F64):
    return torch.eye(4, dtype=dtype).expand(n, 4, 4)


def is_rotation(r, tol):
    eye = torch.eye(3, dtype=r.dtype, device=r.device)
    return close(r.transpose(-1, -2) @ r, eye.expand_as(r), tol) and \
        close(torch.linalg.det(r), torch.ones(r.shape[:-2], dtype=r.dtype, device=r.device), tol)


# ---------------------------------------------------------------------------- transforms


@FAST
@given(seeds, st.sampled_from(DTYPES))
def test_invert_and_compose_identities(seed, dtype):
    a_from_b, b_from_c, c_from_d = random_rigid(3, gen(seed), dtype)
    tol = 10 * TOL[dtype]
    eye = torch.eye(4, dtype=dtype)
    assert close(g.compose(a_from_b, g.invert(a_from_b)), eye, tol)
    assert close(g.compose(g.invert(a_from_b), a_from_b), eye, tol)
    assert close(g.invert(g.invert(a_from_b)), a_from_b, tol)
    assert close(g.invert(a_from_b), torch.linalg.inv(a_from_b), tol)
    assert close(g.invert(g.compose(a_from_b, b_from_c)),
                 g.compose(g.invert(b_from_c), g.invert(a_from_b)), tol)
    assert close(g.compose(g.compose(a_from_b, b_from_c), c_from_d),
                 g.compose(a_from_b, g.compose(b_from_c, c_from_d)), tol)


@FAST
@given(seeds)
def test_relative_and_sim3_inverse(seed):
    world_from_cam0, world_from_cam1 = random_rigid(2, gen(seed))
    cam0_from_cam1 = g.relative(world_from_cam0, world_from_cam1)
    assert close(g.compose(world_from_cam0, cam0_from_cam1), world_from_cam1, 1e-12)
    sim3 = g.make_transform(2.5 * world_from_cam0[:3, :3], world_from_cam0[:3, 3])
    assert close(g.compose(sim3, g.invert_sim3(sim3)), torch.eye(4, dtype=F64), 1e-12)
    assert close(g.invert_sim3(world_from_cam1), g.invert(world_from_cam1), 1e-12)


def test_transform_points_broadcasts_and_directions_ignore_translation():
    gen_ = gen(0)
    a_from_b = random_rigid(2, gen_)
    points = torch.randn(2, 5, 3, generator=gen_, dtype=F64)
    moved = g.transform_points(a_from_b, points)
    for i in range(2):
        homog = torch.cat([points[i], torch.ones(5, 1, dtype=F64)], -1)
        assert close(moved[i], (homog @ a_from_b[i].T)[:, :3], 1e-12)
    # one transform for a (height, width, 3) grid of points via a trailing singleton
    grid = torch.randn(4, 6, 3, generator=gen_, dtype=F64)
    assert close(g.transform_points(a_from_b[0, None], grid),
                 g.transform_points(a_from_b[0], grid.reshape(-1, 3)).reshape(4, 6, 3), 1e-12)
    dirs = g.transform_directions(a_from_b, points)
    assert close(dirs, moved - a_from_b[:, None, :3, 3], 1e-12)
    assert close(g.camera_centers(a_from_b),
                 g.transform_points(a_from_b, torch.zeros(2, 1, 3, dtype=F64))[:, 0], 1e-15)


def test_make_transform_layout_and_shape_errors():
    r = torch.eye(3)
    t = torch.tensor([1.0, 2.0, 3.0])
    expected = torch.tensor([[1.0, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]])
    assert torch.equal(g.make_transform(r, t), expected)
    assert g.make_transform(r, t.expand(5, 3)).shape == (5, 4, 4)
    with pytest.raises(GeometryError, match="rotation"):
        g.make_transform(torch.eye(4), t)
    with pytest.raises(GeometryError, match="a_from_b"):
        g.invert(torch.eye(3))


def test_make_transform_broadcasts_both_ways_without_importing_sympy():
    """Batch dims broadcast from either side; and not through torch.broadcast_shapes, whose first
    call imports sympy (most of a second), checked in a fresh interpreter."""
    import subprocess
    import sys

    r = random_rotation(4, gen(0))[:, None]  # (4, 1, 3, 3)
    t = torch.randn(3, 3, generator=gen(1), dtype=F64)  # (3, 3)
    m = g.make_transform(r, t)
    assert m.shape == (4, 3, 4, 4)
    assert torch.equal(m[2, 1, :3, :3], r[2, 0]) and torch.equal(m[2, 1, :3, 3], t[1])
    with pytest.raises(RuntimeError):
        g.make_transform(r[:, 0], t)  # (4,) against (3,)
    code = ("import sys, torch; from flowcam_cli import geometry as g; "
            "g.make_transform(torch.eye(3).expand(2, 3, 3), torch.zeros(3)); print('sympy' in sys.modules)")
    fresh = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert fresh.stdout.strip() == "False"


# ---------------------------------------------------------------------------- rotations


def test_quaternion_convention_pins():
    # 90 degrees about +z maps +x to +y (Hamilton, active rotation).
    q = torch.tensor([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)], dtype=F64)
    r = g.rotation_from_quat_wxyz(q)
    assert close(r @ torch.tensor([1.0, 0, 0], dtype=F64), torch.tensor([0.0, 1, 0], dtype=F64),
                 1e-15)
    assert close(g.rotation_from_quat_xyzw(q.roll(-1)), r, 0)
    assert close(g.quat_xyzw_from_rotation(r), q.roll(-1), 1e-15)
    # 180 degrees about x: w = 0, the Shepperd branch on x.
    q_pi = g.quat_wxyz_from_rotation(torch.diag(torch.tensor([1.0, -1, -1], dtype=F64)))
    assert close(q_pi.abs(), torch.tensor([0.0, 1, 0, 0], dtype=F64), 1e-15)
    with pytest.raises(GeometryError, match="zero norm"):
        g.rotation_from_quat_wxyz(torch.zeros(4))


@FAST
@given(seeds, st.sampled_from(DTYPES), st.sampled_from([1.0, 1e-3, 1e-7]))
def test_quaternion_round_trips(seed, dtype, w_scale):
    # w_scale shrinks w so that near-pi rotations (w ~ 0) are well represented
    q = torch.randn(8, 4, generator=gen(seed), dtype=F64)
    q[:, 0] = q[:, 0].abs() * w_scale
    q = (q / q.norm(dim=-1, keepdim=True)).to(dtype)
    r = g.rotation_from_quat_wxyz(q)
    assert is_rotation(r, 5 * TOL[dtype])
    q_back = g.quat_wxyz_from_rotation(r)
    assert (q_back[:, 0] >= 0).all()
    # the sign at w = 0 is a free choice: compare up to sign
    sign = torch.where((q_back * q).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(dtype)
    assert close(sign * q_back, q, 5 * TOL[dtype])
    assert close(g.rotation_from_quat_xyzw(g.quat_xyzw_from_rotation(r)), r, 5 * TOL[dtype])


def _axis_angle(seed, angles, dtype=F64):
    axis = torch.randn(len(angles), 3, generator=gen(seed), dtype=F64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    return (axis * torch.tensor(angles, dtype=F64)[:, None]).to(dtype)


@FAST
@given(seeds, st.lists(st.one_of(st.just(0.0), st.floats(1e-150, 1e-6),
                                 st.floats(1e-6, math.pi - 1e-3),
                                 st.floats(math.pi - 1e-3, math.pi - 1e-9)),
                       min_size=1, max_size=6))
def test_axis_angle_round_trip_float64(seed, angles):
    aa = _axis_angle(seed, angles)
    r = g.rotation_from_axis_angle(aa)
    assert is_rotation(r, 1e-14)
    back = g.axis_angle_from_rotation(r)
    scale = torch.tensor(angles, dtype=F64)[:, None]
    assert close(back, aa, 1e-12)
    # relative accuracy near 0
    tiny = scale[:, 0] < 1e-6
    assert ((back - aa).norm(dim=-1)[tiny] <= 1e-9 * scale[tiny, 0]).all()
    assert close(g.rotation_angle(r), scale[:, 0], 1e-12)
    assert close(g.rotation_from_axis_angle(back), r, 1e-12)


@FAST
@given(seeds, st.sampled_from(DTYPES))
def test_rotation_to_axis_angle_round_trip(seed, dtype):
    r = random_rotation(8, gen(seed), dtype)
    r_pi = g.rotation_from_axis_angle(_axis_angle(seed, [math.pi], dtype))  # exactly pi
    r = torch.cat([r, r_pi, torch.eye(3, dtype=dtype)[None]])
    aa = g.axis_angle_from_rotation(r)
    assert close(g.rotation_from_axis_angle(aa), r, 10 * TOL[dtype])
    assert (aa.norm(dim=-1) <= math.pi + 10 * TOL[dtype]).all()


def test_axis_angle_matches_quaternion_and_pins_angle_accuracy():
    aa = torch.tensor([[0.0, 0.0, 0.5], [1e-9, 0.0, 0.0], [0.0, 3.0, 0.0]], dtype=F64)
    half = aa.norm(dim=-1, keepdim=True) / 2
    q = torch.cat([half.cos(), half.sin() * aa / aa.norm(dim=-1, keepdim=True)], -1)
    assert close(g.rotation_from_axis_angle(aa), g.rotation_from_quat_wxyz(q), 1e-15)
    # the trace formula arccos((tr - 1) / 2) would give ~1e-8 here
    angle = g.rotation_angle(g.rotation_from_axis_angle(aa))
    assert abs(float(angle[1]) - 1e-9) < 1e-20
    assert float(g.rotation_angle(torch.diag(torch.tensor([1.0, -1, -1])))) == pytest.approx(math.pi)


def test_rotation_gradients_finite_at_identity_and_zero():
    zero = torch.zeros(3, dtype=F64, requires_grad=True)
    g.rotation_from_axis_angle(zero).sum().backward()
    assert torch.isfinite(zero.grad).all()
    eye = torch.eye(3, dtype=F64, requires_grad=True)
    (g.rotation_angle(eye) + g.axis_angle_from_rotation(eye).sum()).backward()
    assert torch.isfinite(eye.grad).all()


@FAST
@given(seeds, st.floats(0, 1))
def test_slerp(seed, t):
    q0, q1 = g.quat_wxyz_from_rotation(random_rotation(2, gen(seed)))
    assert close(g.slerp(q0, q1, 0.0), q0, 1e-15)
    end = g.slerp(q0, q1, 1.0)
    assert close(g.rotation_from_quat_wxyz(end), g.rotation_from_quat_wxyz(q1), 1e-12)
    # constant angular speed along the shorter arc, also when q1 is given with the other sign
    r0, r1 = g.rotation_from_quat_wxyz(q0), g.rotation_from_quat_wxyz(q1)
    total = g.rotation_angle(r0.T @ r1)
    for q1_signed in (q1, -q1):
        rt = g.rotation_from_quat_wxyz(g.slerp(q0, q1_signed, t))
        assert float(g.rotation_angle(r0.T @ rt)) == pytest.approx(t * float(total), abs=1e-9)
        assert float(g.rotation_angle(rt.T @ r1)) == pytest.approx((1 - t) * float(total), abs=1e-9)
    # identical inputs (the small-angle branch)
    assert close(g.slerp(q0, q0, t), q0, 1e-15)


@FAST
@given(seeds, st.sampled_from(DTYPES))
def test_orthonormalize(seed, dtype):
    gen_ = gen(seed)
    r = random_rotation(4, gen_, F64)
    noisy = r + 1e-3 * torch.randn(4, 3, 3, generator=gen_, dtype=F64)
    fixed = g.orthonormalize(noisy.to(dtype))
    assert fixed.dtype == dtype
    assert is_rotation(fixed, 5 * TOL[dtype])
    assert close(fixed.to(F64), r, 3e-3)
    assert close(g.orthonormalize(r), r, 1e-14)
    reflection = r @ torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=F64))
    assert is_rotation(g.orthonormalize(reflection), 1e-12)


def test_orthonormalize_gradcheck():
    m = g.rotation_from_axis_angle(torch.tensor([0.3, -0.2, 0.9], dtype=F64)) + 0.1 * torch.eye(3, dtype=F64)
    assert torch.autograd.gradcheck(g.orthonormalize, (m.requires_grad_(),))


# ---------------------------------------------------------------------------- camera paths


def test_interpolate_path_passes_through_keys_and_is_smooth():
    gen_ = gen(3)
    keys = g.make_transform(g.rotation_from_axis_angle(0.4 * torch.randn(6, 3, generator=gen_,
                                                                          dtype=F64)),
                            torch.randn(6, 3, generator=gen_, dtype=F64))
    at_keys = g.interpolate_path(keys, torch.arange(6, dtype=F64))
    assert close(at_keys, keys, 1e-12)
    assert close(at_keys[:, :3, 3], keys[:, :3, 3], 0)  # centres exactly
    fine = g.interpolate_path(keys, torch.linspace(0, 5, 501, dtype=F64))
    assert is_rotation(fine[:, :3, :3], 1e-12)
    # continuous: small steps between neighbouring samples, no jumps at the keys
    steps = g.relative(fine[:-1], fine[1:])
    assert g.rotation_angle(steps[:, :3, :3]).max() < 0.05
    assert g.camera_centers(steps).norm(dim=-1).max() < 0.1
    # two keys: a straight line at constant speed
    line = g.interpolate_path(keys[:2], torch.tensor([0.25], dtype=F64))
    assert close(line[0, :3, 3], 0.75 * keys[0, :3, 3] + 0.25 * keys[1, :3, 3], 1e-12)
    with pytest.raises(GeometryError, match="times must lie"):
        g.interpolate_path(keys, torch.tensor([5.5], dtype=F64))


def test_interpolate_path_is_c1_and_reproduces_quadratics():
    gen_ = gen(8)
    i = torch.arange(6, dtype=F64)
    rot = g.rotation_from_axis_angle(0.5 * torch.randn(6, 3, generator=gen_, dtype=F64))
    keys = g.make_transform(rot, torch.stack([i, i**2, -2 * i], -1))
    # central-difference tangents are exact for a quadratic: interior segments reproduce it
    mid = g.interpolate_path(keys, torch.tensor([1.5, 2.25, 3.7], dtype=F64))
    t = torch.tensor([1.5, 2.25, 3.7], dtype=F64)
    assert close(g.camera_centers(mid), torch.stack([t, t**2, -2 * t], -1), 1e-12)
    # C1 at the interior keys: velocity and angular velocity agree from both sides
    h = 1e-5
    for k in (1.0, 2.0, 3.0, 4.0):
        before, at, after = g.interpolate_path(keys, torch.tensor([k - h, k, k + h], dtype=F64))
        v_left = (g.camera_centers(at) - g.camera_centers(before)) / h
        v_right = (g.camera_centers(after) - g.camera_centers(at)) / h
        assert close(v_left, v_right, 1e-3 * float(v_left.norm()))
        w_left = g.axis_angle_from_rotation(before[:3, :3].T @ at[:3, :3]) / h
        w_right = g.axis_angle_from_rotation(at[:3, :3].T @ after[:3, :3]) / h
        assert close(w_left, w_right, 1e-3 * float(w_left.norm()))


# ---------------------------------------------------------------------------- OpenGL bridge


def test_opengl_bridge():
    world_from_cam = random_rigid(3, gen(1))
    gl = g.opengl_from_opencv(world_from_cam)
    assert close(g.opencv_from_opengl(gl), world_from_cam, 0)
    assert close(g.camera_centers(gl), g.camera_centers(world_from_cam), 0)
    # the OpenGL camera looks down its -z (the OpenCV +z) and its +y is OpenCV's up (-y)
    axis = torch.eye(3, dtype=F64)
    assert close(g.transform_directions(gl, -axis[2:3]),
                 g.transform_directions(world_from_cam, axis[2:3]), 1e-15)
    assert close(g.transform_directions(gl, axis[1:2]),
                 g.transform_directions(world_from_cam, -axis[1:2]), 1e-15)
    assert close(g.transform_directions(gl, axis[0:1]),
                 g.transform_directions(world_from_cam, axis[0:1]), 0)


# ---------------------------------------------------------------------------- cameras


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_camera_follows_dtype_device_and_pins_principal_point(dtype, device):
    k = g.intrinsics_matrix(100.0, 110.0, 32.0, 24.0, dtype=dtype, device=device)
    assert k.dtype == dtype and k.device.type == device
    assert torch.equal(k.cpu(), torch.tensor([[100.0, 0, 32], [0, 110, 24], [0, 0, 1]], dtype=dtype))
    pixels, z = g.project_points(torch.tensor([[0.0, 0.0, 2.0]], dtype=dtype, device=device), k)
    assert torch.equal(pixels.cpu(), torch.tensor([[32.0, 24.0]], dtype=dtype))
    assert float(z) == 2.0  # in front
    # +x right and +y down in the image
    pixels, _ = g.project_points(torch.tensor([[1.0, 1.0, 2.0]], dtype=dtype, device=device), k)
    assert torch.allclose(pixels.cpu(), torch.tensor([[82.0, 79.0]], dtype=dtype))
    assert g.intrinsics_matrix(torch.tensor([1.0, 2.0], dtype=F64), 1, 0, 0).shape == (2, 3, 3)


def test_pixel_grid_centres():
    grid = g.pixel_grid(3, 4, dtype=F64)
    assert grid.shape == (3, 4, 2)
    assert grid[0, 0].tolist() == [0.5, 0.5]
    assert grid[2, 3].tolist() == [3.5, 2.5]  # (x, y) = (col + 0.5, row + 0.5)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_unproject_project_round_trip(dtype, device):
    gen_ = gen(5)
    depth = (torch.rand(2, 5, 7, generator=gen_, dtype=F64) * 4 + 0.5).to(dtype).to(device)
    k = torch.stack([g.intrinsics_matrix(60.0, 50.0, 3.4, 2.6, dtype=dtype, device=device),
                     g.intrinsics_matrix(40.0, 45.0, 3.0, 2.0, dtype=dtype, device=device)])
    k[1, 0, 1] = 0.7  # skew
    points = g.unproject_depth(depth, k)
    assert points.shape == (2, 5, 7, 3)
    assert torch.equal(points[..., 2], depth)  # z-depth, not ray distance
    pixels, z = g.project_points(points, k[:, None])
    grid = g.pixel_grid(5, 7, dtype=dtype, device=device)
    assert torch.allclose(pixels, grid.expand_as(pixels), atol=50 * TOL[dtype])
    assert torch.equal(z, depth)


def test_project_points_behind_camera_is_finite():
    k = g.intrinsics_matrix(100.0, 100.0, 50.0, 50.0, dtype=F64)
    points = torch.tensor([[0.1, 0.0, 0.0], [0.1, 0.2, -3.0], [0.0, 0.0, 1.0]], dtype=F64,
                          requires_grad=True)
    pixels, z = g.project_points(points, k)
    assert torch.isfinite(pixels).all()
    assert z.tolist() == [0.0, -3.0, 1.0]
    assert pixels[1, 0] > 1e6  # far outside the image, not mirrored into it
    pixels.sum().backward()
    assert torch.isfinite(points.grad).all()


def test_scale_intrinsics_respects_pixel_centres():
    k = g.intrinsics_matrix(500.0, 400.0, 320.0, 240.0, dtype=F64)
    small = g.scale_intrinsics(k, (480, 640), (240, 320))
    assert small.tolist() == [[250.0, 0, 160], [0, 200, 120], [0, 0, 1]]
    # pixel (0, 0) of the half-size image covers pixels 0..1 of the full one: its centre (0.5,
    # 0.5) is the full image's corner point (1.0, 1.0), so both see the same ray
    ray_small = g.unproject_depth(torch.ones(1, 1, dtype=F64), small)[0, 0]
    full_point = torch.tensor([[1.0, 1.0]], dtype=F64)
    ray_full = torch.cat([(full_point - k[:2, 2]) / k.diagonal()[:2], torch.ones(1, 1, dtype=F64)], -1)
    assert close(ray_small, ray_full[0], 1e-15)
    with pytest.raises(GeometryError):
        g.scale_intrinsics(k, (0, 640), (240, 320))


# ---------------------------------------------------------------------------- pose-induced flow


def test_pose_induced_flow_identity_is_zero():
    k = g.intrinsics_matrix(50.0, 50.0, 8.0, 6.0, dtype=F64)
    flow = g.pose_induced_flow(torch.full((12, 16), 3.0, dtype=F64), k, torch.eye(4, dtype=F64))
    assert flow.shape == (12, 16, 2)
    assert close(flow, torch.zeros_like(flow), 1e-12)


@pytest.mark.parametrize("dtype", DTYPES)
def test_pose_induced_flow_translation_sign(dtype):
    # Camera t+1 sits tx to the right of camera t (both looking down +z); a fronto-parallel
    # plane at depth d. Then camt_from_camt1 translates by +tx, a point seen at pixel u in t+1
    # is at u + fx tx / d in t: flow_x = +fx tx / d (the scene shifts left as the camera moves
    # right). With cam_{t+1}_from_cam_t's translation t' = -tx this is flow_x = -fx t' / d.
    fx, tx, d = 80.0, 0.3, 4.0
    k = g.intrinsics_matrix(fx, 70.0, 10.0, 7.0, dtype=dtype)
    world_from_camt = torch.eye(4, dtype=dtype)
    world_from_camt1 = g.make_transform(torch.eye(3, dtype=dtype), torch.tensor([tx, 0, 0], dtype=dtype))
    camt_from_camt1 = g.relative(world_from_camt, world_from_camt1)
    flow = g.pose_induced_flow(torch.full((2, 14, 20), d, dtype=dtype), k, camt_from_camt1)
    assert flow.shape == (2, 14, 20, 2)
    assert torch.allclose(flow[..., 0], torch.full_like(flow[..., 0], fx * tx / d), atol=1e-5)
    assert torch.allclose(flow[..., 1], torch.zeros_like(flow[..., 1]), atol=1e-5)
    camt1_from_camt = g.invert(camt_from_camt1)
    assert float(camt1_from_camt[0, 3]) == pytest.approx(-tx)


def test_pose_induced_flow_gradcheck():
    k = g.intrinsics_matrix(20.0, 22.0, 3.0, 2.5, dtype=F64)
    depth = (torch.rand(5, 6, generator=gen(6), dtype=F64) + 1).requires_grad_()
    camt_from_camt1 = random_rigid(1, gen(6))[0]
    camt_from_camt1[:3, 3] *= 0.1
    assert torch.autograd.gradcheck(lambda d, t: g.pose_induced_flow(d, k, t),
                                    (depth, camt_from_camt1.requires_grad_()))


def test_pose_induced_flow_pure_rotation_is_depth_independent():
    fx, theta = 60.0, 0.1
    # principal point on the centre of pixel (row 11, col 15)
    k = g.intrinsics_matrix(fx, 60.0, 15.5, 11.5, dtype=F64)
    # camera t+1 is turned by theta about y relative to camera t: its optical axis points
    # to +x in camera t, so its principal point lands at cx + fx tan(theta) in t
    rot = g.rotation_from_axis_angle(torch.tensor([0.0, theta, 0.0], dtype=F64))
    camt_from_camt1 = g.make_transform(rot, torch.zeros(3, dtype=F64))
    depths = torch.rand(2, 24, 32, generator=gen(7), dtype=F64) * 10 + 0.5
    flow = g.pose_induced_flow(depths, k, camt_from_camt1)
    assert close(flow[0], flow[1], 1e-10)
    assert flow[0, 11, 15].tolist() == pytest.approx([fx * math.tan(theta), 0.0], abs=1e-12)
    # the homography K R K^-1 on the pixel grid
    grid = g.pixel_grid(24, 32, dtype=F64)
    homog = torch.cat([grid, torch.ones(24, 32, 1, dtype=F64)], -1) @ (k @ rot @ torch.linalg.inv(k)).T
    assert close(flow[0], homog[..., :2] / homog[..., 2:] - grid, 1e-10)


# ---------------------------------------------------------------------------- Procrustes


def _problem(seed, pairs=2, points=40, dtype=F64, scale=1.0):
    gen_ = gen(seed)
    a = torch.randn(pairs, points, 3, generator=gen_, dtype=F64)
    b_from_a = random_rigid(pairs, gen_)
    b = scale * g.transform_points(b_from_a, a)
    w = torch.rand(pairs, points, generator=gen_, dtype=F64) + 0.05
    return a.to(dtype), b.to(dtype), w.to(dtype), b_from_a, gen_


@FAST
@given(seeds)
def test_procrustes_recovers_rigid_exactly(seed):
    a, b, w, b_from_a, _ = _problem(seed)
    assert close(g.weighted_procrustes(a, b, w), b_from_a, 1e-9)


@FAST
@given(seeds)
def test_procrustes_with_noise_within_tolerance(seed):
    a, b, w, b_from_a, gen_ = _problem(seed, points=200)
    sigma = 1e-3
    fit = g.weighted_procrustes(a, b + sigma * torch.randn(b.shape, generator=gen_, dtype=F64), w)
    # rotation error ~ sigma / (spread sqrt(n)) ~ 1e-4 rad; stated bound 10 sigma
    assert g.rotation_angle(fit[:, :3, :3].transpose(-1, -2) @ b_from_a[:, :3, :3]).max() < 10 * sigma
    assert (fit[:, :3, 3] - b_from_a[:, :3, 3]).norm(dim=-1).max() < 10 * sigma


@FAST
@given(seeds)
def test_procrustes_ignores_zero_weight_outliers(seed):
    a, b, w, b_from_a, gen_ = _problem(seed)
    outliers_a = 100 * torch.randn(2, 10, 3, generator=gen_, dtype=F64)
    outliers_b = 100 * torch.randn(2, 10, 3, generator=gen_, dtype=F64)
    fit = g.weighted_procrustes(torch.cat([a, outliers_a], 1), torch.cat([b, outliers_b], 1),
                                torch.cat([w, torch.zeros(2, 10, dtype=F64)], 1))
    assert close(fit, b_from_a, 1e-9)


def test_procrustes_integer_weights_equal_repeated_points():
    a, _, _, _, gen_ = _problem(11, pairs=1, points=12)
    b = a + 0.05 * torch.randn(a.shape, generator=gen_, dtype=F64)  # noisy: weights matter
    w = torch.randint(1, 4, (1, 12), generator=gen_).to(F64)
    repeats = w[0].long()
    fit = g.weighted_procrustes(a, b, w, with_scale=True)
    fit_repeated = g.weighted_procrustes(a[0].repeat_interleave(repeats, 0)[None],
                                         b[0].repeat_interleave(repeats, 0)[None],
                                         torch.ones(1, int(repeats.sum()), dtype=F64), with_scale=True)
    assert close(fit, fit_repeated, 1e-12)
    assert not close(fit, g.weighted_procrustes(a, b, torch.ones_like(w), with_scale=True), 1e-6)


@FAST
@given(seeds)
def test_procrustes_never_returns_a_reflection(seed):
    a, b, w, _, _ = _problem(seed)
    mirror = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=F64))
    fit = g.weighted_procrustes(a, b @ mirror, w)
    assert is_rotation(fit[:, :3, :3], 1e-12)
    # a flat (planar) point set: the mirrored fit is a proper rotation that matches exactly
    flat_a = a.clone()
    flat_a[..., 2] = 0
    fit = g.weighted_procrustes(flat_a, flat_a @ mirror, w)
    assert is_rotation(fit[:, :3, :3], 1e-12)
    assert close(g.transform_points(fit, flat_a), flat_a @ mirror, 1e-9)


@FAST
@given(seeds)
def test_procrustes_float32_agrees_with_float64(seed):
    a, b, w, b_from_a, gen_ = _problem(seed)
    b = b + 1e-3 * torch.randn(b.shape, generator=gen_, dtype=F64)
    fit64 = g.weighted_procrustes(a, b, w)
    fit32 = g.weighted_procrustes(a.float(), b.float(), w.float())
    assert fit32.dtype == F32
    assert close(fit32.double(), fit64, 1e-5)


@FAST
@given(seeds, st.floats(0.1, 10))
def test_procrustes_similarity_recovers_scale(seed, scale):
    a, b, w, b_from_a, _ = _problem(seed, scale=scale)
    fit = g.weighted_procrustes(a, b, w, with_scale=True)
    expected = b_from_a.clone()
    expected[:, :3] *= scale
    assert close(fit, expected, 1e-9 * scale)
    s, r, t = g.umeyama(a[0], b[0])
    assert float(s) == pytest.approx(scale, rel=1e-12)
    assert close(r, b_from_a[0, :3, :3], 1e-12)
    assert close(t, scale * b_from_a[0, :3, 3], 1e-9 * scale)
    _, r_rigid, _ = g.umeyama(a[0], g.transform_points(b_from_a[0], a[0]), with_scale=False)
    assert close(r_rigid, b_from_a[0, :3, :3], 1e-12)


def test_procrustes_gradcheck_including_repeated_singular_values():
    a, b, w, _, _ = _problem(2, pairs=2, points=6)
    assert torch.autograd.gradcheck(
        lambda a, b, w: g.weighted_procrustes(a, b, w, with_scale=True),
        (a.requires_grad_(), b.requires_grad_(), w.requires_grad_()))
    # cube corners: an isotropic covariance, all singular values equal (generic SVD backward: NaN)
    cube = torch.tensor([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)],
                        dtype=F64)[None]
    cube_b = g.transform_points(random_rigid(1, gen(4)), cube)
    assert torch.autograd.gradcheck(lambda a, b: g.weighted_procrustes(a, b, torch.ones(1, 8, dtype=F64)),
                                    (cube.clone().requires_grad_(), cube_b.requires_grad_()))


@pytest.mark.parametrize("case", ["identical", "collinear", "zero_weight"])
@pytest.mark.parametrize("dtype", DTYPES)
def test_procrustes_degenerate_pairs_flagged_with_finite_gradients(case, dtype):
    a, b, w, b_from_a, gen_ = _problem(1, pairs=2, points=10)
    if case == "identical":
        a[1] = torch.tensor([0.3, -1.0, 2.0], dtype=F64)
    elif case == "collinear":
        a[1] = torch.linspace(-1, 1, 10, dtype=F64)[:, None] * torch.tensor([1.0, 2.0, 3.0], dtype=F64) + 0.5
    else:
        w[1] = 0
    b[1] = g.transform_points(b_from_a[1], a[1])
    a, b, w = (x.to(dtype).requires_grad_() for x in (a, b, w))
    fit, valid = g.weighted_procrustes(a, b, w, raise_on_degenerate=False, with_scale=True)
    assert valid.tolist() == [True, False]
    assert torch.equal(fit[1], torch.eye(4, dtype=dtype))
    assert close(fit[0].double(), b_from_a[0], 50 * TOL[dtype])
    (fit * torch.randn(fit.shape, generator=gen_, dtype=F64).to(dtype)).sum().backward()
    for x in (a, b, w):
        assert torch.isfinite(x.grad).all()
        assert (x.grad[1] == 0).all()
    with pytest.raises(GeometryError, match="pair 1"):
        g.weighted_procrustes(a, b, w)


def test_procrustes_guard_messages():
    a, b, w, _, _ = _problem(0, pairs=3, points=10)
    w_few = w.clone()
    w_few[2, 2:] = 0
    with pytest.raises(GeometryError, match=r"pair 2 .*only 2 points"):
        g.weighted_procrustes(a, b, w_few)
    with pytest.raises(GeometryError, match=r"pair 0 .*total weight"):
        g.weighted_procrustes(a, b, w * 1e-9)
    a_line = a.clone()
    a_line[1] = torch.arange(10, dtype=F64)[:, None] * torch.tensor([0.0, 0.0, 1.0], dtype=F64)
    with pytest.raises(GeometryError, match=r"pair 1 .*collinear"):
        g.weighted_procrustes(a_line, b, w)
    a_same = a.clone()
    a_same[0] = 5.0
    with pytest.raises(GeometryError, match=r"pair 0 .*coincident"):
        g.weighted_procrustes(a_same, b, w)
    with pytest.raises(GeometryError, match=">= 0"):
        g.weighted_procrustes(a, b, -w)
    with pytest.raises(GeometryError, match="shape"):
        g.weighted_procrustes(a, b[:, :5], w)
    # collinear is fine for umeyama (the roll about the line is free), coincident is not
    s, r, _ = g.umeyama(a_line[1], 2 * a_line[1])
    assert float(s) == pytest.approx(2.0) and is_rotation(r, 1e-12)
    with pytest.raises(GeometryError, match="umeyama needs at least 3 points"):
        g.umeyama(a_same[0], b[0])
    with pytest.raises(GeometryError, match="umeyama needs at least 3 points"):
        g.umeyama(a[0, :2], b[0, :2])


@pytest.mark.parametrize("device", DEVICES)
def test_procrustes_follows_device(device):
    a, b, w, b_from_a, _ = _problem(9)
    fit, valid = g.weighted_procrustes(a.to(device).float(), b.to(device).float(),
                                       w.to(device).float(), raise_on_degenerate=False)
    assert fit.device.type == device and valid.device.type == device and fit.dtype == F32
    assert close(fit.cpu().double(), b_from_a, 1e-5)


# ---------------------------------------------------------------------------- chaining


@FAST
@given(seeds)
def test_chain_relative_reproduces_trajectory(seed):
    world_from_cam = random_rigid(6, gen(seed))
    steps = g.relative(world_from_cam[:-1], world_from_cam[1:])
    chained = g.chain_relative(steps)
    assert chained.shape == (6, 4, 4)
    assert torch.equal(chained[0], torch.eye(4, dtype=F64))
    assert close(chained, g.compose(g.invert(world_from_cam[0]), world_from_cam), 1e-10)


def _sim3(seed, scale):
    gen_ = gen(seed)
    rigid = random_rigid(1, gen_)[0]
    return g.make_transform(scale * rigid[:3, :3], rigid[:3, 3])


@pytest.mark.parametrize("k", [2, 5])
@FAST
@given(seed=seeds, scale=st.floats(0.05, 20))
def test_sim3_from_shared_frames_recovers_known_sim3(k, seed, scale):
    world_b_from_cam = random_rigid(7, gen(seed + 1))
    a_from_b = _sim3(seed, scale)
    world_a_from_cam = g.apply_sim3(a_from_b, world_b_from_cam)
    assert is_rotation(world_a_from_cam[:, :3, :3], 1e-12)  # scale moved the centres only
    assert close(g.camera_centers(world_a_from_cam),
                 g.transform_points(a_from_b, g.camera_centers(world_b_from_cam)[None])[0],
                 1e-9 * scale)
    found = g.sim3_from_shared_frames(world_a_from_cam[-k:], world_b_from_cam[-k:])
    assert close(found, a_from_b, 1e-9 * max(scale, 1))
    assert close(g.apply_sim3(found, world_b_from_cam), world_a_from_cam, 1e-9 * max(scale, 1))


def test_sim3_from_shared_frames_rejects_coincident_centres():
    still = random_rigid(1, gen(0)).expand(3, 4, 4).clone()
    still[:, :3, :3] = random_rotation(3, gen(1))
    with pytest.raises(GeometryError, match="coincide in window b"):
        g.sim3_from_shared_frames(random_rigid(3, gen(2)), still)
    with pytest.raises(GeometryError, match="k >= 2"):
        g.sim3_from_shared_frames(still[:1], still[:1])
