"""Registered tasks, in registry order (this order defines ``task_id``)."""

from .phone_on_base import PhoneOnBase
from .slide_block_to_color_target import SlideBlockToColorTarget

TASK_CLASSES = (
    SlideBlockToColorTarget,
    PhoneOnBase,
)
