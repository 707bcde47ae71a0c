"""The world's textures are cached per world (an env builds in 0.5 s instead of 2-3 s the second
time); the cache gives exactly the textures that drawing them afresh gives."""

import numpy as np

import flexrig_env
from flexrig_env.assets import world as world_module
from flexrig_env.assets.textures import cube_texture, noise_texture
from flexrig_env.scenario import Scenario, WorldSpec


def test_cached_textures_are_the_ones_drawn_from_the_seed():
    sc = Scenario(world=WorldSpec(seed=3, rows=1, cols=2, texture_size=32))
    first = flexrig_env.parallel_env(scenario=sc, perception=None)
    again = flexrig_env.parallel_env(scenario=sc, perception=None)  # from the cache
    cubes = sum(h for _, _, h in sc.world.column_layout())
    rng = np.random.default_rng(3)  # the world's order: the floor, then each cube
    expected = [noise_texture(rng, world_module.FLOOR_TEXTURE_SIZE, levels=6, octaves=6, tileable=True)]
    expected += [cube_texture(rng, 32) for _ in range(cubes)]
    model = again.model
    names = ["floor_tex"] + [f"cube{c}_{k}_tex" for c, (_, _, h) in enumerate(sc.world.column_layout())
                             for k in range(h)]
    for name, image in zip(names, expected):
        tex = model.texture(name)
        start, size = int(model.tex_adr[tex.id]), image.size
        np.testing.assert_array_equal(model.tex_data[start:start + size], image.reshape(-1), err_msg=name)
    np.testing.assert_array_equal(first.model.tex_data, model.tex_data)
    other = flexrig_env.parallel_env(scenario=sc.replace(world=WorldSpec(seed=4, rows=1, cols=2, texture_size=32)),
                                     perception=None)
    assert not np.array_equal(other.model.tex_data, model.tex_data)  # another seed, other textures
