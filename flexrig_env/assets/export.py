"""Write the exact scene that was flown as MJCF: ``scene.xml`` plus its textures as PNG files.

The world's textures are generated in memory (MuJoCo cannot write buffer textures to XML); here
each one is saved as a PNG beside the XML and referenced by file, with the cube layout that
reproduces the same texture data (a test checks the reloaded model against the simulated one).
MuJoCo's XML writer prints numbers with 6 significant digits, so derived values such as the yaw
gear ``d / b`` read back equal to about 1e-6, relative.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from flexrig_env.assets.world import build_scene
from flexrig_env.params import PHYSICS_DT
from flexrig_env.runs import atomic_write_text, save_png
from flexrig_env.scenario import Scenario

TEXTURE_FOLDER = "textures"


def export_scene(scenario: Scenario, folder: str | Path, physics_dt: float = PHYSICS_DT) -> Path:
    """Write ``folder/scene.xml`` and ``folder/textures/*.png``; returns the XML's path."""
    folder = Path(folder)
    spec = build_scene(scenario, physics_dt=physics_dt)
    spec.modelfiledir = str(folder.resolve()) + "/"
    for tex in spec.textures:
        if not len(tex.data):
            continue  # builtin (the sky): written as attributes
        image = np.frombuffer(bytes(tex.data), np.uint8).reshape(tex.height, tex.width, tex.nchannel)
        name = f"{TEXTURE_FOLDER}/{tex.name}.png"
        save_png(folder / name, image)
        tex.data = b""
        tex.file = name
        if tex.type == mujoco.mjtTexture.mjTEXTURE_CUBE:
            tex.gridsize = [6, 1]  # six faces stacked vertically, MuJoCo's +X, -X, +Y, -Y, +Z, -Z order
            tex.gridlayout = "RLUDFB"
    return atomic_write_text(folder / "scene.xml", spec.to_xml())
