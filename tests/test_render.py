import numpy as np
import pytest
import trimesh

from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.render.renderer import Light, MeshRenderer


def test_sphere_depth_matches_analytic():
    radius, centre = 50.0, np.array([60.0, 50.0, 1000.0])
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    ppm = 2.0
    r = MeshRenderer(sphere.vertices + centre, sphere.faces).render(200, 240, ppm)
    ys, xs = np.mgrid[0:200, 0:240]
    dx, dy = xs / ppm - centre[0], ys / ppm - centre[1]
    inside = dx**2 + dy**2 < (0.9 * radius) ** 2
    truth = centre[2] - np.sqrt(radius**2 - dx[inside] ** 2 - dy[inside] ** 2)
    assert r.mask[inside].all()
    assert np.abs(r.depth[inside] - truth).max() < 0.05
    # Points are the pixel rays' hits: x, y from the pixel grid, z the depth.
    np.testing.assert_allclose(r.points[inside][:, 0], xs[inside] / ppm)
    np.testing.assert_allclose(r.points[inside][:, 2], r.depth[inside])
    outside = dx**2 + dy**2 > (1.01 * radius) ** 2
    assert not r.mask[outside].any() and np.isnan(r.depth[outside]).all()


def test_a_moved_renderer_renders_as_one_built_where_it_was_moved():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=30.0)
    v, shift = sphere.vertices + [40.0, 40.0, 500.0], np.array([7.5, -4.25, 3.0])
    base = MeshRenderer(v, sphere.faces)
    before = base.render(120, 140, 2.0)
    moved, built = base.moved(shift).render(120, 140, 2.0), MeshRenderer(v + shift, sphere.faces).render(120, 140, 2.0)
    assert np.array_equal(moved.pixels, built.pixels) and len(moved.pixels) > 1000
    np.testing.assert_allclose(moved.hit_depth, built.hit_depth, atol=1e-4)
    np.testing.assert_allclose(moved.hit_colour, built.hit_colour, atol=1e-6)
    again = base.render(120, 140, 2.0)  # the original stays where it was
    assert np.array_equal(again.pixels, before.pixels) and np.array_equal(again.hit_depth, before.hit_depth)

def test_barycentrics_reconstruct_hit_points():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=30.0)
    v = sphere.vertices + [40, 40, 500]
    r = MeshRenderer(v, sphere.faces).render(160, 160, 2.0)
    m = r.mask
    tri = sphere.faces[r.triangle_ids[m]]
    recon = np.einsum("pk,pkc->pc", r.barycentrics[m], v[tri])
    assert np.abs(recon - r.points[m]).max() < 1e-3


def test_landmarks_land_on_rendered_landmark_pixels(default_model):
    m = default_model
    ppm = 1.8
    pose = WeakPerspectivePose.from_euler(ppm, 15, -8, 4, tx=320, ty=240, depth_offset=1000)
    shape = m.instance(m.sample_alpha(np.random.default_rng(7)))
    renderer = MeshRenderer(pose.to_camera(shape, ppm), m.triangles)
    r = renderer.render(480, 640, ppm)
    visible = renderer.visible()
    projected = pose.project(shape[m.landmark_ids])
    rows, cols = np.nonzero(r.mask)
    tri_of_pixel = r.triangle_ids[rows, cols]
    errors = []
    for k, vid in enumerate(m.landmark_ids):
        if not visible[vid]:
            continue
        # Recover where the renderer put the vertex: within one triangle, pixel = sum_k w_k P_k,
        # so the triangle's corners P (3, 2) follow by least squares from its pixels.
        best = None
        for t in np.flatnonzero((m.triangles == vid).any(axis=1)):
            sel = tri_of_pixel == t
            if sel.sum() >= 3 and (best is None or sel.sum() > best[1].sum()):
                best = (t, sel)
        if best is None:
            continue
        t, sel = best
        w = r.barycentrics[rows[sel], cols[sel]]
        corners, *_ = np.linalg.lstsq(w, np.column_stack([cols[sel], rows[sel]]).astype(float), rcond=None)
        rendered = corners[list(m.triangles[t]).index(vid)]
        errors.append(np.hypot(*(rendered - projected[k])))
    assert len(errors) >= 40
    assert max(errors) < 0.5


def test_visibility_hides_far_side():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=30.0)
    v = sphere.vertices + [40, 40, 500]
    vis = MeshRenderer(v, sphere.faces).visible()
    front = sphere.vertices[:, 2] < -5
    back = sphere.vertices[:, 2] > 5
    assert vis[front].all() and not vis[back].any()


def test_lambertian_shading():
    # A plane facing the camera, lit head-on then at 60 degrees.
    v = np.array([[0, 0, 100], [100, 0, 100], [0, 100, 100], [100, 100, 100]], float)
    t = np.array([[0, 2, 1], [1, 2, 3]])
    r = MeshRenderer(v, t)
    albedo = np.full((4, 3), 0.8)
    head_on = r.render(50, 50, 0.4, albedo=albedo, light=Light((0, 0, -1), ambient=0.2, diffuse=0.8)).image
    slanted = r.render(50, 50, 0.4, albedo=albedo, light=Light((np.sin(np.pi / 3), 0, -0.5), ambient=0.2, diffuse=0.8)).image
    np.testing.assert_allclose(head_on[20, 20], 0.8 * (0.2 + 0.8), atol=1e-6)
    np.testing.assert_allclose(slanted[20, 20], 0.8 * (0.2 + 0.8 * 0.5), atol=1e-6)


def _plane_with_fin():
    """A floor (z = 1000 mm) facing the camera and a wall standing out of it toward the camera
    (x = 50 mm, 30 mm tall), so a light from +x shades the floor on the wall's -x side."""
    floor = trimesh.Trimesh([[-10, -10, 1000], [110, -10, 1000], [110, 110, 1000], [-10, 110, 1000]],
                            [[0, 1, 2], [0, 2, 3]])  # flat: every vertex normal is the plane's
    wall = trimesh.creation.box(extents=(2.0, 100.0, 30.0))
    wall.apply_translation((50.0, 50.0, 985.0))
    mesh = trimesh.util.concatenate([floor, wall])
    return mesh.vertices, mesh.faces


def test_cast_shadows_leave_the_ambient_term_only():
    vertices, faces = _plane_with_fin()
    d = np.array([1.0, 0.0, -1.0]) / np.sqrt(2.0)  # from +x, 45 degrees off the view
    light = Light(direction=tuple(d), ambient=0.3, diffuse=0.7)
    r = MeshRenderer(vertices, faces)
    lit = r.render(100, 100, 1.0, light=light, shade=True)
    shadowed = r.render(100, 100, 1.0, light=light, shade=True, shadows=True)
    base = 0.7  # the default grey albedo
    # The floor beside the wall, toward -x: 30 mm of wall at 45 degrees shades x in (20, 49).
    rows = slice(30, 70)
    in_shadow = shadowed.image[rows, 25:45, 0]
    np.testing.assert_allclose(in_shadow, base * 0.3, atol=1e-6)
    np.testing.assert_allclose(lit.image[rows, 25:45, 0], base * (0.3 + 0.7 * d @ [0, 0, -1]), atol=1e-3)
    # Out of the wall's shadow (far -x, and the +x side) both renders agree.
    np.testing.assert_allclose(shadowed.image[rows, 5:15], lit.image[rows, 5:15], atol=1e-9)
    np.testing.assert_allclose(shadowed.image[rows, 60:95], lit.image[rows, 60:95], atol=1e-9)


def test_the_highlight_is_where_the_normal_halves_light_and_view():
    radius, centre = 40.0, np.array([50.0, 50.0, 1000.0])
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    d = np.array([0.0, 0.0, -1.0])  # the light beside the camera: the highlight at the sphere's front
    matte = MeshRenderer(sphere.vertices + centre, sphere.faces).render(100, 100, 1.0, light=Light(direction=tuple(d)))
    shiny = MeshRenderer(sphere.vertices + centre, sphere.faces).render(
        100, 100, 1.0, light=Light(direction=tuple(d), ambient=0.2, diffuse=0.5, specular=0.3, shininess=20.0))
    extra = shiny.image[..., 0] - 0.7 * (0.2 + 0.5 * (matte.image[..., 0] / 0.7 - 0.35) / 0.65)
    # Lambertian part recovered from the matte render (ambient 0.35, diffuse 0.65 there); the
    # rest is 0.3 (n . h)^20 with h = the view direction: 0.3 at the front, about 0 at 60 degrees.
    assert extra[50, 50] == pytest.approx(0.3, abs=0.01)
    ys, xs = np.mgrid[0:100, 0:100]
    off = np.hypot(xs - 50, ys - 50) > radius * np.sin(np.radians(60))
    assert np.abs(extra[off & matte.mask]).max() < 0.01
