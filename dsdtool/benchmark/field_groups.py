"""The OpenOOD groups of the demo's shift families (its ``report tables --groups``; docs/demo.md).

- ``near``: the other-camera ``domain`` split, the synthetic analogue of DDAD and Cityscapes
  (the same task and kind of scene, another camera and other places): a semantic-free but
  whole-image shift that a good depth network should partly survive.
- ``covariate``: the same scenes under weather, light and image corruptions (fog, rain, night,
  dusk, and the ``datasets corrupt`` families such as contrast, shot_noise, defocus_blur), the
  analogue of KITTI-C: the pixels change, the scene does not.
- ``far``: none. The synthetic world renders one kind of scene (roads for the car, terrain for
  the drone); a far split would be another kind of scene (Mid-Air seen by a KITTI network),
  which the demo does not render, so the leaderboard's Far_AUROC stays empty.
"""

from __future__ import annotations

NEAR_FAMILIES = ("domain",)


def demo_groups(ood_refs) -> tuple[tuple[str, tuple[str, ...]], ...]:
    """((group, (DATASET:SPLIT, ...)), ...) of the demo's table splits: ``domain`` near, the rest covariate."""
    near, covariate = [], []
    for dataset, split in ood_refs:
        family = split.removeprefix("test_")
        (near if any(family.startswith(f) for f in NEAR_FAMILIES) else covariate).append(f"{dataset}:{split}")
    return tuple((g, tuple(m)) for g, m in (("near", near), ("covariate", covariate)) if m)
