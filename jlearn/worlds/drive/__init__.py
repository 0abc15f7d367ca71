"""The driving world (drive-design.md, "World"): track layouts and ground textures,
the car's camera, the car, and the simulated teacher. Worlds know nothing of learners."""

from jlearn.worlds.drive import camera, car, teacher, track  # noqa: F401
