"""The metrics' names as results, reports and configs spell them: av2's result names for the 2023 metrics (the keys of
``results_to_dict``), ours for the 2024 challenge's mean. A ``StrEnum``: each member is its string. Imports nothing.
"""

from __future__ import annotations

from enum import StrEnum


class MetricName(StrEnum):
    EPE_3WAY = "EPE 3-Way Average"
    EPE_FOREGROUND_DYNAMIC = "EPE/Foreground/Dynamic"
    EPE_FOREGROUND_STATIC = "EPE/Foreground/Static"
    EPE_BACKGROUND_STATIC = "EPE/Background/Static"
    DYNAMIC_IOU = "Dynamic IoU"
    ACCURACY_RELAX_FOREGROUND_DYNAMIC = "Accuracy Relax/Foreground/Dynamic"
    ACCURACY_STRICT_FOREGROUND_DYNAMIC = "Accuracy Strict/Foreground/Dynamic"
    #: The 2024 challenge's mean dynamic normalized EPE over its classes (lower is better).
    BUCKETED_DYNAMIC_NORMALIZED_EPE = "Bucketed Mean Dynamic Normalized EPE"


#: The meta-classes of the 2024 challenge and of DeltaFlow's loss (the authors' ``av2_eval`` groups), by av2's
#: category names; any other category is BACKGROUND.
META_CLASS_NAMES: dict[str, tuple[str, ...]] = {
    "BACKGROUND": ("NONE",),
    "CAR": ("REGULAR_VEHICLE",),
    "OTHER_VEHICLES": ("BOX_TRUCK", "LARGE_VEHICLE", "RAILED_VEHICLE", "TRUCK", "TRUCK_CAB", "VEHICULAR_TRAILER",
                       "ARTICULATED_BUS", "BUS", "SCHOOL_BUS"),
    "PEDESTRIAN": ("PEDESTRIAN", "STROLLER", "WHEELCHAIR", "OFFICIAL_SIGNALER"),
    "WHEELED_VRU": ("BICYCLE", "BICYCLIST", "MOTORCYCLE", "MOTORCYCLIST", "WHEELED_DEVICE", "WHEELED_RIDER"),
}  # fmt: skip
#: av2's scene-flow category names in index order (``AnnotationCategories``; 0 = NONE), as av2's
#: ``CATEGORY_TO_INDEX`` numbers them.
_AV2_CATEGORIES = ("NONE", "ANIMAL", "ARTICULATED_BUS", "BICYCLE", "BICYCLIST", "BOLLARD", "BOX_TRUCK", "BUS",
                   "CONSTRUCTION_BARREL", "CONSTRUCTION_CONE", "DOG", "LARGE_VEHICLE", "MESSAGE_BOARD_TRAILER",
                   "MOBILE_PEDESTRIAN_CROSSING_SIGN", "MOTORCYCLE", "MOTORCYCLIST", "OFFICIAL_SIGNALER", "PEDESTRIAN",
                   "RAILED_VEHICLE", "REGULAR_VEHICLE", "SCHOOL_BUS", "SIGN", "STOP_SIGN", "STROLLER", "TRAFFIC_LIGHT_TRAILER",
                   "TRUCK", "TRUCK_CAB", "VEHICULAR_TRAILER", "WHEELCHAIR", "WHEELED_DEVICE", "WHEELED_RIDER")  # fmt: skip
CATEGORY_INDEX: dict[str, int] = {name: index for index, name in enumerate(_AV2_CATEGORIES)}
#: Meta-class → av2 scene-flow category indices (0 = background).
META_CLASS_CATEGORIES: dict[str, tuple[int, ...]] = {
    meta: tuple(CATEGORY_INDEX[name] for name in names) for meta, names in META_CLASS_NAMES.items()
}


__all__ = ["CATEGORY_INDEX", "META_CLASS_CATEGORIES", "META_CLASS_NAMES", "MetricName"]
