"""The synthetic world: parametric objects in their canonical frames, rendered along hand-held
orbits with exact ground truth (see docs/data-layout.md).

    from every9d.data.synthetic import SynthConfig, generate_world
    ids = generate_world(Path("world"), SynthConfig(videos_per_category=2))
    from every9d.data.synthetic.layout import load_sequence
    seq = load_sequence(Path("world"), ids[0])
"""

from every9d.data.synthetic.families import CATEGORIES, FAMILIES, ObjectModel, make_object
from every9d.data.synthetic.world import BAD_KINDS, SynthConfig, generate_video, generate_world, plan_videos

__all__ = [
    "BAD_KINDS",
    "CATEGORIES",
    "FAMILIES",
    "ObjectModel",
    "SynthConfig",
    "generate_video",
    "generate_world",
    "make_object",
    "plan_videos",
]
