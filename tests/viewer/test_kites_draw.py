"""KiteMeshes.draw on a real viser server: what it sends (int16 millimetres), what it skips,
and that it never overwrites an array viser still holds."""

import numpy as np
import pytest
import viser

from viewer.kites import MM, KiteMeshes, build_layout, look


@pytest.fixture
def server():
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


def layout_and_positions(n=6):
    names = ["matisse-bands", "matisse-confetti", "matisse-leaves"]
    layout = build_layout([look(f"k{k}", 3, 6, names[k % 3]) for k in range(n)])
    positions = np.random.default_rng(1).normal(size=(layout.n_points, 3)).astype(np.float32)
    return layout, positions


def millimetres(positions, gather):
    return np.floor(np.take(positions, gather, axis=0).astype(np.float64) * MM + 0.5)


def test_draw_gives_each_mesh_its_gathered_vertices_in_int16_millimetres(server):
    layout, positions = layout_and_positions()
    meshes = KiteMeshes(server)
    meshes.show(layout, positions)
    for handle in meshes._handles:
        assert handle.scale == 1.0 / MM
    for _step in range(3):
        positions = positions + np.float32(0.5)
        meshes.draw(positions)
        for handle, gather in zip(meshes._handles, layout.gather, strict=True):
            assert handle.vertices.dtype == np.int16
            assert np.array_equal(handle.vertices, millimetres(positions, gather))
            assert np.abs(handle.vertices / MM - np.take(positions, gather, axis=0)).max() <= 0.0005 + 1e-6


def test_a_mesh_with_a_point_beyond_the_int16_range_goes_as_float32_millimetres(server):
    layout, positions = layout_and_positions()
    meshes = KiteMeshes(server)
    meshes.show(layout, positions)
    far = positions.copy()
    far[layout.offsets[1]] = (40.0, -3.0, 2.0)  # m: 40,000 mm does not fit an int16
    meshes.draw(far)
    for c, (handle, gather) in enumerate(zip(meshes._handles, layout.gather, strict=True)):
        if 1 in layout.owner[c]:  # a mesh drawing some of kite 1
            assert handle.vertices.dtype == np.float32
            assert np.allclose(handle.vertices, np.take(far, gather, axis=0) * MM)
        else:
            assert handle.vertices.dtype == np.float32  # not moved: still as shown
    meshes.draw(positions)  # back in range
    for handle, gather in zip(meshes._handles, layout.gather, strict=True):
        if handle.vertices.dtype == np.int16:
            assert np.array_equal(handle.vertices, millimetres(positions, gather))
    assert any(h.vertices.dtype == np.int16 for h in meshes._handles)


def test_only_the_meshes_that_moved_are_sent(server, monkeypatch):
    layout, positions = layout_and_positions()
    meshes = KiteMeshes(server)
    meshes.show(layout, positions)
    sent = []
    real = meshes._stream.send

    def recording(updates):
        sent.extend(next(c for c, h in enumerate(meshes._handles) if h is handle) for handle, _ in updates)
        real(updates)

    monkeypatch.setattr(meshes._stream, "send", recording)
    meshes.draw(positions)
    assert sent == []  # nothing moved since show
    moved = positions.copy()
    moved[layout.offsets[2]] += 1.0  # one point of kite 2
    meshes.draw(moved)
    want = [c for c, owner in enumerate(layout.owner) if 2 in owner]  # the meshes drawing some of kite 2
    assert sent == want and want
    sent.clear()
    meshes.draw(moved)
    assert sent == []


def test_a_frame_viser_still_holds_is_never_overwritten(server):
    layout, positions = layout_and_positions()
    meshes = KiteMeshes(server)
    meshes.show(layout, positions)
    kept = []
    for step in range(1, 13):
        frame = positions + np.float32(step)
        meshes.draw(frame)
        if step % 3 == 0:  # like a queued message or a late client's backlog: a view of that frame
            kept.append((step, meshes._handles[0].vertices))
    for step, view in kept:
        assert np.array_equal(view, millimetres(positions + np.float32(step), layout.gather[0]))
    assert len(meshes._pool) <= KiteMeshes.POOL
