"""The small synthetic worlds the tests build: plain scenes (no clutter, no shadows), no progress bar."""

from every9d.data.synthetic import SynthConfig, generate_world


def quick_world(root, categories, videos_per_category: int, frames: int, size: int, n_bad: int = 0) -> list[str]:
    """`generate_world` into `root` (replacing what is there) with the tests' shared settings; the video ids."""
    config = SynthConfig(
        categories=tuple(categories),
        videos_per_category=videos_per_category,
        frames=frames,
        size=size,
        n_bad=n_bad,
        clutter=False,
        shadows=False,
        overwrite=True,
        progress=False,
    )
    return generate_world(root, config)
