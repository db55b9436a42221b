"""Letterbox and pillarbox bars: the picture inside them, found from the thumbnails' grey ranges
(`Borders`, `picture_box`), and the crop of the source that holds it (`crop_inside`,
`crop_size`, `crop_image`). Pure functions of arrays; the keyframe stage reads the frames and
calls them (`keyframes.decode_keyframes`).
"""

from __future__ import annotations

import math

import numpy as np

BAR_RANGE = 8  # an edge row or column of the thumbnails within this many grey levels in every frame: a bar
MIN_PICTURE_SHARE = 0.25  # bars are stripped only where at least this share of each side remains


class Borders:
    """The grey range of each thumbnail row and column over the frames seen so far (`add`), for
    `picture_box`: letterbox and pillarbox bars are the edge rows and columns that never change."""

    def __init__(self, size: tuple[int, int]):
        width, height = size
        self.low = [np.full(height, 255, np.uint8), np.full(width, 255, np.uint8)]  # per row, per column
        self.high = [np.zeros(height, np.uint8), np.zeros(width, np.uint8)]

    def add(self, thumbnail: np.ndarray) -> None:
        for axis in (0, 1):  # rows (over their pixels: axis 1), then columns (axis 0)
            np.minimum(self.low[axis], thumbnail.min(1 - axis), out=self.low[axis])
            np.maximum(self.high[axis], thumbnail.max(1 - axis), out=self.high[axis])

    def box(self) -> tuple[int, int, int, int]:
        """`picture_box` of what was seen."""
        return picture_box(*(high.astype(int) - low for high, low in zip(self.high, self.low)))


def picture_box(row_range: np.ndarray, column_range: np.ndarray, bar_range: int = BAR_RANGE,
                min_share: float = MIN_PICTURE_SHARE) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1), the end exclusive: the picture inside letterbox or pillarbox bars — the
    edge rows and columns whose grey levels, over all their pixels in every frame, span at most
    `bar_range` (`row_range`, `column_range`: that span per row and per column). The whole image
    where stripping them would leave less than `min_share` of a side (a video that hardly
    varies: the blank and static tests speak for it)."""

    def inside(spans: np.ndarray) -> tuple[int, int]:
        changing = np.flatnonzero(spans > bar_range)
        if changing.size == 0 or changing[-1] + 1 - changing[0] < min_share * spans.size:
            return 0, spans.size
        return int(changing[0]), int(changing[-1]) + 1

    (y0, y1), (x0, x1) = inside(np.asarray(row_range)), inside(np.asarray(column_range))
    return x0, y0, x1, y1


def source_box(box: tuple[int, int, int, int], thumb_size: tuple[int, int], size: tuple[int, int]) -> list[int]:
    """A thumbnail box (x0, y0, x1, y1) in the source's pixels."""
    sx, sy = size[0] / thumb_size[0], size[1] / thumb_size[1]
    return [round(box[0] * sx), round(box[1] * sy), round(box[2] * sx), round(box[3] * sy)]


def crop_size(crop: list[int] | None, size: tuple[int, int] | None = None) -> tuple[int, int]:
    """(width, height) of a crop (x0, y0, x1, y1, the end exclusive); None: the whole `size`."""
    return size if crop is None else (crop[2] - crop[0], crop[3] - crop[1])


def crop_image(image: np.ndarray, crop: list[int] | None) -> np.ndarray:
    """The pixels of `image` inside a crop (a view, no copy); None: the whole image."""
    return image if crop is None else image[crop[1]:crop[3], crop[0]:crop[2]]


def crop_inside(box: tuple[int, int, int, int], thumb_size: tuple[int, int], size: tuple[int, int]) -> list[int]:
    """The source pixels that surely lie inside the picture a thumbnail `box` (`picture_box`)
    holds. Where the thumbnails are smaller than the source, a picture's edge lies within the
    thumbnail pixel on either side of the box's edge (the first changing one holds some picture,
    the last unchanging one may hold a little), so each barred side is moved in by one thumbnail
    pixel and one source pixel more (the resize's blend); at the source's size the box is exact."""

    def inside(start: int, end: int, thumb: int, source: int) -> tuple[int, int]:
        scale = source / thumb
        if scale <= 1:
            return start, end
        return (0 if start == 0 else math.ceil((start + 1) * scale) + 1,
                source if end == thumb else math.floor((end - 1) * scale) - 1)

    (x0, x1), (y0, y1) = (inside(box[0], box[2], thumb_size[0], size[0]),
                          inside(box[1], box[3], thumb_size[1], size[1]))
    return [x0, y0, x1, y1]
