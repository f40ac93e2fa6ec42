"""World: bounded memory of the exact primitive distance."""
import numpy as np

from maps import Circle, World


def test_primitive_distance_memory_is_bounded_whatever_the_primitive_count():
    """15,000 circles or a 40,000-vertex polygon: the distance blocks stay within a few BLOCK_BYTES
    (the unbounded n × M arrays of a naive vectorisation would be GiBs for a map's cells)."""
    import tracemalloc

    from maps.geometry import Polygon
    from maps.world import BLOCK_BYTES

    rng = np.random.default_rng(0)
    many = World(bounds=(0, 0, 20, 20), primitives=tuple(Circle(center=rng.uniform(0, 20, 2), radius=0.05)
                                                         for _ in range(15_000)))
    ang = np.linspace(0, 2 * np.pi, 40_000, endpoint=False)
    big = World(bounds=(0, 0, 20, 20), primitives=(Polygon(vertices=np.column_stack([10 + 3 * np.cos(ang),
                                                                                     10 + 3 * np.sin(ang)])),))
    for world, n in ((many, 3000), (big, 400)):
        pts = rng.uniform(0, 20, (n, 2))
        tracemalloc.start()
        d = world.primitive_distance(pts)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert peak < 3 * BLOCK_BYTES, peak
        # still exact: the same values as the primitives' own distances (1e-12 m: round-off only)
        ref = np.min([p.signed_distance(pts[:50]) for p in world.primitives], axis=0)
        np.testing.assert_allclose(d[:50], ref, atol=1e-12)
