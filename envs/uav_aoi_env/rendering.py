"""Numpy-only drawing of ``UavAoIEnv`` frames: anti-aliased discs, rings and lines on an RGB canvas and a 5x7 bitmap font.

Nothing here imports more than numpy at import time, so that ``uav_aoi_env`` stays a numpy and
Gymnasium package. ``HumanWindow`` (``render_mode="human"``) imports matplotlib when it first shows a frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.error import DependencyNotInstalled

FRAME_WIDTH = 600
FRAME_HEIGHT = 700
# Number of recent UAV cells that a frame draws as the UAV's path.
PATH_LENGTH = 10

_LEFT, _TOP, _GRID_PX = 30, 12, 558
_LEGEND_TOP = _TOP + _GRID_PX + 28

Color = tuple[int, int, int]
_BACKGROUND: Color = (255, 255, 255)
_CELL: Color = (241, 243, 246)
_GRID_LINE: Color = (208, 213, 220)
_INK: Color = (34, 38, 46)
_MUTED: Color = (110, 116, 128)
_UAV: Color = (24, 52, 110)
_PATH: Color = (0, 114, 178)
_LINK: Color = (204, 51, 153)
# Age colour scale: fresh (age 1) green, amber half-way, stale (age A_max) red.
_AGE_STOPS = np.array([(44, 162, 95), (254, 196, 79), (215, 48, 39)], dtype=np.float32)

# ---------------------------------------------------------------------------------------------- 5x7 font
# One glyph per character: 7 rows of 5 pixels ("#" on), plus 2 rows below the baseline for the
# descenders of g, j, p, q, y and µ. Lower-case letters follow the HD44780 LCD font.
_GLYPH_ROWS: dict[str, tuple[str, ...]] = {
    " ": (".....", ".....", ".....", ".....", ".....", ".....", "....."),
    "0": (".###.", "#...#", "#..##", "#.#.#", "##..#", "#...#", ".###."),
    "1": ("..#..", ".##..", "..#..", "..#..", "..#..", "..#..", ".###."),
    "2": (".###.", "#...#", "....#", "...#.", "..#..", ".#...", "#####"),
    "3": ("#####", "...#.", "..#..", "...#.", "....#", "#...#", ".###."),
    "4": ("...#.", "..##.", ".#.#.", "#..#.", "#####", "...#.", "...#."),
    "5": ("#####", "#....", "####.", "....#", "....#", "#...#", ".###."),
    "6": ("..##.", ".#...", "#....", "####.", "#...#", "#...#", ".###."),
    "7": ("#####", "....#", "...#.", "..#..", ".#...", ".#...", ".#..."),
    "8": (".###.", "#...#", "#...#", ".###.", "#...#", "#...#", ".###."),
    "9": (".###.", "#...#", "#...#", ".####", "....#", "...#.", ".##.."),
    "A": (".###.", "#...#", "#...#", "#####", "#...#", "#...#", "#...#"),
    "B": ("####.", "#...#", "#...#", "####.", "#...#", "#...#", "####."),
    "C": (".###.", "#...#", "#....", "#....", "#....", "#...#", ".###."),
    "D": ("###..", "#..#.", "#...#", "#...#", "#...#", "#..#.", "###.."),
    "E": ("#####", "#....", "#....", "####.", "#....", "#....", "#####"),
    "F": ("#####", "#....", "#....", "####.", "#....", "#....", "#...."),
    "G": (".###.", "#...#", "#....", "#.###", "#...#", "#...#", ".####"),
    "H": ("#...#", "#...#", "#...#", "#####", "#...#", "#...#", "#...#"),
    "I": (".###.", "..#..", "..#..", "..#..", "..#..", "..#..", ".###."),
    "J": ("..###", "...#.", "...#.", "...#.", "...#.", "#..#.", ".##.."),
    "K": ("#...#", "#..#.", "#.#..", "##...", "#.#..", "#..#.", "#...#"),
    "L": ("#....", "#....", "#....", "#....", "#....", "#....", "#####"),
    "M": ("#...#", "##.##", "#.#.#", "#.#.#", "#...#", "#...#", "#...#"),
    "N": ("#...#", "#...#", "##..#", "#.#.#", "#..##", "#...#", "#...#"),
    "O": (".###.", "#...#", "#...#", "#...#", "#...#", "#...#", ".###."),
    "P": ("####.", "#...#", "#...#", "####.", "#....", "#....", "#...."),
    "Q": (".###.", "#...#", "#...#", "#...#", "#.#.#", "#..#.", ".##.#"),
    "R": ("####.", "#...#", "#...#", "####.", "#.#..", "#..#.", "#...#"),
    "S": (".####", "#....", "#....", ".###.", "....#", "....#", "####."),
    "T": ("#####", "..#..", "..#..", "..#..", "..#..", "..#..", "..#.."),
    "U": ("#...#", "#...#", "#...#", "#...#", "#...#", "#...#", ".###."),
    "V": ("#...#", "#...#", "#...#", "#...#", "#...#", ".#.#.", "..#.."),
    "W": ("#...#", "#...#", "#...#", "#.#.#", "#.#.#", "#.#.#", ".#.#."),
    "X": ("#...#", "#...#", ".#.#.", "..#..", ".#.#.", "#...#", "#...#"),
    "Y": ("#...#", "#...#", ".#.#.", "..#..", "..#..", "..#..", "..#.."),
    "Z": ("#####", "....#", "...#.", "..#..", ".#...", "#....", "#####"),
    "a": (".....", ".....", ".###.", "....#", ".####", "#...#", ".####"),
    "b": ("#....", "#....", "#.##.", "##..#", "#...#", "#...#", "####."),
    "c": (".....", ".....", ".###.", "#....", "#....", "#...#", ".###."),
    "d": ("....#", "....#", ".##.#", "#..##", "#...#", "#...#", ".####"),
    "e": (".....", ".....", ".###.", "#...#", "#####", "#....", ".###."),
    "f": ("..##.", ".#..#", ".#...", "###..", ".#...", ".#...", ".#..."),
    "g": (".....", ".....", ".####", "#...#", "#...#", "#...#", ".####", "....#", ".###."),
    "h": ("#....", "#....", "#.##.", "##..#", "#...#", "#...#", "#...#"),
    "i": ("..#..", ".....", ".##..", "..#..", "..#..", "..#..", ".###."),
    "j": ("...#.", ".....", "..##.", "...#.", "...#.", "...#.", "...#.", "#..#.", ".##.."),
    "k": ("#....", "#....", "#..#.", "#.#..", "##...", "#.#..", "#..#."),
    "l": (".##..", "..#..", "..#..", "..#..", "..#..", "..#..", ".###."),
    "m": (".....", ".....", "##.#.", "#.#.#", "#.#.#", "#...#", "#...#"),
    "n": (".....", ".....", "#.##.", "##..#", "#...#", "#...#", "#...#"),
    "o": (".....", ".....", ".###.", "#...#", "#...#", "#...#", ".###."),
    "p": (".....", ".....", "####.", "#...#", "#...#", "#...#", "####.", "#....", "#...."),
    "q": (".....", ".....", ".####", "#...#", "#...#", "#...#", ".####", "....#", "....#"),
    "r": (".....", ".....", "#.##.", "##..#", "#....", "#....", "#...."),
    "s": (".....", ".....", ".###.", "#....", ".###.", "....#", "####."),
    "t": (".#...", ".#...", "###..", ".#...", ".#...", ".#..#", "..##."),
    "u": (".....", ".....", "#...#", "#...#", "#...#", "#..##", ".##.#"),
    "v": (".....", ".....", "#...#", "#...#", "#...#", ".#.#.", "..#.."),
    "w": (".....", ".....", "#...#", "#...#", "#.#.#", "#.#.#", ".#.#."),
    "x": (".....", ".....", "#...#", ".#.#.", "..#..", ".#.#.", "#...#"),
    "y": (".....", ".....", "#...#", "#...#", "#...#", "#...#", ".####", "....#", ".###."),
    "z": (".....", ".....", "#####", "...#.", "..#..", ".#...", "#####"),
    ".": (".....", ".....", ".....", ".....", ".....", ".##..", ".##.."),
    ",": (".....", ".....", ".....", ".....", ".##..", "..#..", ".#..."),
    ":": (".....", ".##..", ".##..", ".....", ".##..", ".##..", "....."),
    ";": (".....", ".##..", ".##..", ".....", ".##..", "..#..", ".#..."),
    "/": (".....", "....#", "...#.", "..#..", ".#...", "#....", "....."),
    "=": (".....", ".....", "#####", ".....", "#####", ".....", "....."),
    "-": (".....", ".....", ".....", "#####", ".....", ".....", "....."),
    "+": (".....", "..#..", "..#..", "#####", "..#..", "..#..", "....."),
    "(": ("...#.", "..#..", ".#...", ".#...", ".#...", "..#..", "...#."),
    ")": (".#...", "..#..", "...#.", "...#.", "...#.", "..#..", ".#..."),
    "[": (".###.", ".#...", ".#...", ".#...", ".#...", ".#...", ".###."),
    "]": (".###.", "...#.", "...#.", "...#.", "...#.", "...#.", ".###."),
    "%": ("##...", "##..#", "...#.", "..#..", ".#...", "#..##", "...##"),
    "<": ("...#.", "..#..", ".#...", "#....", ".#...", "..#..", "...#."),
    ">": (".#...", "..#..", "...#.", "....#", "...#.", "..#..", ".#..."),
    "_": (".....", ".....", ".....", ".....", ".....", ".....", "#####"),
    "#": (".#.#.", ".#.#.", "#####", ".#.#.", "#####", ".#.#.", ".#.#."),
    "*": (".....", "..#..", "#.#.#", ".###.", "#.#.#", "..#..", "....."),
    "!": ("..#..", "..#..", "..#..", "..#..", "..#..", ".....", "..#.."),
    "?": (".###.", "#...#", "....#", "...#.", "..#..", ".....", "..#.."),
    "|": ("..#..", "..#..", "..#..", "..#..", "..#..", "..#..", "..#.."),
    "'": ("..#..", "..#..", ".#...", ".....", ".....", ".....", "....."),
    "·": (".....", ".....", ".....", "..#..", ".....", ".....", "....."),
    "λ": ("##...", "..#..", "..#..", ".#.#.", ".#.#.", "#...#", "#...#"),
    "µ": (".....", ".....", "#...#", "#...#", "#...#", "##.##", "#.#.#", "#....", "#...."),
}
# GLYPH_HEIGHT is the cap height that text is placed by; descenders hang below it.
GLYPH_WIDTH, GLYPH_HEIGHT = 5, 7
_GLYPHS: dict[str, np.ndarray] = {
    char: np.array([[pixel == "#" for pixel in row] for row in rows], dtype=bool) for char, rows in _GLYPH_ROWS.items()
}


def text_width(text: str, scale: int = 2) -> int:
    """Width in pixels of ``text`` drawn by ``draw_text`` at ``scale`` (one blank column between glyphs)."""
    return max(0, len(text) * (GLYPH_WIDTH + 1) * scale - scale)


def draw_text(
    canvas: np.ndarray,
    text: str,
    x: float,
    y: float,
    color: Color,
    scale: int = 2,
    anchor: str = "left",
    valign: str = "top",
) -> None:
    """
    Draw ``text`` with the built-in 5x7 font; characters it lacks are drawn as ``?``.

    :param canvas: ``(H, W, 3)`` float canvas, modified in place
    :param text: the text (one line)
    :param x: left edge (``anchor="left"``), centre (``"center"``) or right edge (``"right"``) in pixels
    :param y: top of the capitals (``valign="top"``) or their middle (``"middle"``) in pixels
    :param color: RGB colour
    :param scale: size of one font pixel in canvas pixels
    :param anchor: horizontal alignment: ``"left"``, ``"center"`` or ``"right"``
    :param valign: vertical alignment: ``"top"`` or ``"middle"``
    """
    width = text_width(text, scale)
    left = {"left": x, "center": x - width / 2, "right": x - width}[anchor]
    top = y - GLYPH_HEIGHT * scale / 2 if valign == "middle" else y
    left, top = round(left), round(top)
    block = np.ones((scale, scale), dtype=bool)
    for index, char in enumerate(text):
        glyph = _GLYPHS.get(char, _GLYPHS["?"])
        mask = np.kron(glyph, block)
        gx = left + index * (GLYPH_WIDTH + 1) * scale
        _paint(canvas, gx, top, mask.astype(np.float32), color)


# ---------------------------------------------------------------------------------------------- primitives
def _paint(canvas: np.ndarray, x0: int, y0: int, alpha: np.ndarray, color: Color) -> None:
    """Blend ``color`` into ``canvas`` with coverage ``alpha`` placed at (x0, y0), clipped to the canvas."""
    height, width = canvas.shape[:2]
    ys, xs = max(0, -y0), max(0, -x0)
    ye, xe = min(alpha.shape[0], height - y0), min(alpha.shape[1], width - x0)
    if ye <= ys or xe <= xs:
        return
    region = canvas[y0 + ys : y0 + ye, x0 + xs : x0 + xe]
    region += alpha[ys:ye, xs:xe, None] * (np.asarray(color, dtype=np.float32) - region)


def _pixel_grid(x0: float, y0: float, x1: float, y1: float) -> tuple[int, int, np.ndarray, np.ndarray]:
    """Integer box covering [x0, x1] x [y0, y1] and the coordinates of its pixel centres."""
    left, top = int(np.floor(x0)), int(np.floor(y0))
    right, bottom = int(np.ceil(x1)) + 1, int(np.ceil(y1)) + 1
    ys, xs = np.ogrid[top:bottom, left:right]
    return left, top, xs.astype(np.float32) + 0.5, ys.astype(np.float32) + 0.5


def fill_rect(canvas: np.ndarray, x0: float, y0: float, x1: float, y1: float, color: Color) -> None:
    """Fill the pixels of the rectangle [x0, x1) x [y0, y1)."""
    height, width = canvas.shape[:2]
    left, top = max(0, round(x0)), max(0, round(y0))
    right, bottom = min(width, round(x1)), min(height, round(y1))
    if right > left and bottom > top:
        canvas[top:bottom, left:right] = color


def fill_circle(canvas: np.ndarray, cx: float, cy: float, radius: float, color: Color, opacity: float = 1.0) -> None:
    """Anti-aliased disc of ``radius`` pixels centred on (cx, cy)."""
    left, top, xs, ys = _pixel_grid(cx - radius - 1, cy - radius - 1, cx + radius + 1, cy + radius + 1)
    coverage = np.clip(radius - np.hypot(xs - cx, ys - cy) + 0.5, 0.0, 1.0) * opacity
    _paint(canvas, left, top, coverage, color)


def draw_ring(canvas: np.ndarray, cx: float, cy: float, radius: float, width: float, color: Color) -> None:
    """Anti-aliased circle outline of ``radius`` pixels and line ``width``."""
    outer = radius + width
    left, top, xs, ys = _pixel_grid(cx - outer - 1, cy - outer - 1, cx + outer + 1, cy + outer + 1)
    coverage = np.clip(width / 2 - np.abs(np.hypot(xs - cx, ys - cy) - radius) + 0.5, 0.0, 1.0)
    _paint(canvas, left, top, coverage, color)


def draw_line(
    canvas: np.ndarray, x0: float, y0: float, x1: float, y1: float, width: float, color: Color, opacity: float = 1.0
) -> None:
    """Anti-aliased line segment with round caps."""
    pad = width / 2 + 1
    left, top, xs, ys = _pixel_grid(min(x0, x1) - pad, min(y0, y1) - pad, max(x0, x1) + pad, max(y0, y1) + pad)
    dx, dy = x1 - x0, y1 - y0
    length_sq = dx * dx + dy * dy
    if length_sq == 0.0:
        along = np.zeros_like(xs * ys)
    else:
        along = np.clip(((xs - x0) * dx + (ys - y0) * dy) / length_sq, 0.0, 1.0)
    distance = np.hypot(xs - x0 - along * dx, ys - y0 - along * dy)
    coverage = np.clip(width / 2 - distance + 0.5, 0.0, 1.0) * opacity
    _paint(canvas, left, top, coverage, color)


def draw_dashed_line(
    canvas: np.ndarray,
    x0: float,
    y0: float,
    x1: float,
    y1: float,
    width: float,
    color: Color,
    dash: float = 9.0,
    gap: float = 6.0,
) -> None:
    """Dashed anti-aliased line: dashes of ``dash`` pixels separated by ``gap`` pixels."""
    length = float(np.hypot(x1 - x0, y1 - y0))
    start = 0.0
    while start < length:
        end = min(start + dash, length)
        draw_line(
            canvas,
            x0 + (x1 - x0) * start / length,
            y0 + (y1 - y0) * start / length,
            x0 + (x1 - x0) * end / length,
            y0 + (y1 - y0) * end / length,
            width,
            color,
        )
        start = end + gap


def age_color(age: float, max_aoi: float) -> Color:
    """Colour of an age on the frame's scale: green at 1, amber half-way, red at ``max_aoi``."""
    fraction = 0.0 if max_aoi <= 1 else float(np.clip((age - 1.0) / (max_aoi - 1.0), 0.0, 1.0))
    position = fraction * (len(_AGE_STOPS) - 1)
    low = min(int(position), len(_AGE_STOPS) - 2)
    mixed = _AGE_STOPS[low] + (position - low) * (_AGE_STOPS[low + 1] - _AGE_STOPS[low])
    return (int(mixed[0]), int(mixed[1]), int(mixed[2]))


def format_power(watts: float) -> str:
    """A power with a unit that keeps 3 significant digits: ``31.0 µW``, ``5.05 mW``, ``1.20 W``."""
    for factor, unit in ((1e-6, "µW"), (1e-3, "mW")):
        if abs(watts) < factor * 1e3:
            return f"{watts / factor:.3g} {unit}" if watts / factor >= 100 else f"{watts / factor:#.3g} {unit}"
    return f"{watts:#.3g} W"


def _draw_uav(canvas: np.ndarray, cx: float, cy: float, size: float) -> None:
    """A quadcopter seen from above: two crossed arms, four rotor rings and a body."""
    arm = size * 0.36
    for sx, sy in ((-1, -1), (1, 1), (-1, 1), (1, -1)):
        draw_line(canvas, cx, cy, cx + sx * arm, cy + sy * arm, max(2.0, size * 0.07), _UAV)
    for sx, sy in ((-1, -1), (1, 1), (-1, 1), (1, -1)):
        fill_circle(canvas, cx + sx * arm, cy + sy * arm, size * 0.15, (255, 255, 255), opacity=0.75)
        draw_ring(canvas, cx + sx * arm, cy + sy * arm, size * 0.15, max(1.5, size * 0.045), _UAV)
    fill_circle(canvas, cx, cy, size * 0.12, _UAV)


def _label_color(background: Color) -> Color:
    luminance = 0.299 * background[0] + 0.587 * background[1] + 0.114 * background[2]
    return _INK if luminance > 150 else (255, 255, 255)


# ---------------------------------------------------------------------------------------------- the frame
def draw_frame(
    *,
    grid_size: float,
    n_cells: int,
    device_positions: np.ndarray,
    ages: np.ndarray,
    max_aoi: float,
    path: Sequence[Sequence[float]] | np.ndarray,
    scheduled: int | None,
    power: float | None,
    step: int,
    max_steps: int,
    lam: float,
) -> np.ndarray:
    """
    Draw one frame of the UAV AoI env: the grid with its devices and the UAV on top, a legend strip below.

    :param grid_size: grid side ``L`` in metres
    :param n_cells: cells per side
    :param device_positions: device positions in metres, shape ``(D, 2)``
    :param ages: current ages, shape ``(D,)``; they shade the devices (green fresh, red stale)
    :param max_aoi: the AoI cap ``A_max`` (the red end of the age scale)
    :param path: recent UAV positions in metres, oldest first; the last one is the UAV's position
    :param scheduled: the device served this step (``None`` before the first step)
    :param power: watts of this step's transmission (``None`` before the first step)
    :param step: steps taken in the episode
    :param max_steps: episode length ``T``
    :param lam: λ of the task
    :return: an ``(FRAME_HEIGHT, FRAME_WIDTH, 3)`` uint8 RGB image
    """
    canvas = np.empty((FRAME_HEIGHT, FRAME_WIDTH, 3), dtype=np.float32)
    canvas[:] = _BACKGROUND
    cell_px = _GRID_PX / n_cells

    def to_pixels(position: Sequence[float] | np.ndarray) -> tuple[float, float]:
        # x runs east (right), y north (up): the image's rows run the other way.
        return _LEFT + position[0] / grid_size * _GRID_PX, _TOP + (1.0 - position[1] / grid_size) * _GRID_PX

    # Grid: cells, lines and the cell indices (i along x, j along y) in the margins.
    fill_rect(canvas, _LEFT, _TOP, _LEFT + _GRID_PX, _TOP + _GRID_PX, _CELL)
    for k in range(n_cells + 1):
        offset = round(k * cell_px)
        fill_rect(canvas, _LEFT + offset, _TOP, _LEFT + offset + 1, _TOP + _GRID_PX + 1, _GRID_LINE)
        fill_rect(canvas, _LEFT, _TOP + offset, _LEFT + _GRID_PX + 1, _TOP + offset + 1, _GRID_LINE)
    label_every = max(1, int(np.ceil(24 / cell_px)))
    for k in range(0, n_cells, label_every):
        centre = (k + 0.5) * cell_px
        draw_text(canvas, str(k), _LEFT + centre, _TOP + _GRID_PX + 8, _MUTED, anchor="center")
        draw_text(canvas, str(k), _LEFT - 8, _TOP + _GRID_PX - centre, _MUTED, anchor="center", valign="middle")

    points = [to_pixels(position) for position in np.asarray(path, dtype=np.float64)]
    uav_x, uav_y = points[-1]
    radius = min(cell_px * 0.34, 22.0)

    # Recent path, fading from old (light) to new.
    for index in range(1, len(points)):
        opacity = 0.2 + 0.8 * index / max(1, len(points) - 1)
        (ax, ay), (bx, by) = points[index - 1], points[index]
        draw_line(canvas, ax, ay, bx, by, max(2.0, cell_px * 0.07), _PATH, opacity)
        fill_circle(canvas, ax, ay, max(2.0, cell_px * 0.06), _PATH, opacity)

    # The link from the UAV to the device it serves this step.
    if scheduled is not None:
        sx, sy = to_pixels(device_positions[scheduled])
        draw_dashed_line(canvas, uav_x, uav_y, sx, sy, max(2.0, cell_px * 0.05), _LINK)

    # Devices: a disc shaded by age, labelled with the device index; a ring marks the served one.
    for device, position in enumerate(np.asarray(device_positions, dtype=np.float64)):
        px, py = to_pixels(position)
        color = age_color(float(ages[device]), max_aoi)
        if device == scheduled:
            draw_ring(canvas, px, py, radius + 4, 3.5, _LINK)
        fill_circle(canvas, px, py, radius, color)
        draw_ring(canvas, px, py, radius, 1.5, _INK)
        scale = 2 if radius >= 12 else 1
        draw_text(
            canvas, str(device), px, py - radius * 0.2, _label_color(color), scale=scale, anchor="center", valign="middle"
        )
        # The age itself in a small tag that overlaps the bottom of the disc.
        age_text = f"{ages[device]:g}"
        tag_width, tag_top = text_width(age_text, scale) + 4 * scale, py + radius * 0.45
        tag_height = (GLYPH_HEIGHT + 2) * scale
        fill_rect(canvas, px - tag_width / 2 - 1, tag_top - 1, px + tag_width / 2 + 1, tag_top + tag_height + 1, _INK)
        fill_rect(canvas, px - tag_width / 2, tag_top, px + tag_width / 2, tag_top + tag_height, (255, 255, 255))
        draw_text(canvas, age_text, px, tag_top + scale, _INK, scale=scale, anchor="center")

    _draw_uav(canvas, uav_x, uav_y, cell_px * 0.9)

    _draw_legend(canvas, ages, max_aoi, scheduled, power, step, max_steps, lam)
    return np.rint(canvas).astype(np.uint8)


def _draw_legend(
    canvas: np.ndarray,
    ages: np.ndarray,
    max_aoi: float,
    scheduled: int | None,
    power: float | None,
    step: int,
    max_steps: int,
    lam: float,
) -> None:
    top = _LEGEND_TOP
    fill_rect(canvas, 0, top - 6, FRAME_WIDTH, top - 5, _GRID_LINE)
    row_1, row_2, row_3 = top + 6, top + 32, top + 62
    draw_text(canvas, f"t = {step}/{max_steps}", 16, row_1, _INK)
    draw_text(canvas, f"λ = {lam:g}", 168, row_1, _INK)
    draw_text(canvas, f"mean AoI = {float(np.mean(ages)):.2f}", 300, row_1, _INK)
    if scheduled is None or power is None:
        draw_text(canvas, "power = -  (no device served yet)", 16, row_2, _MUTED)
    else:
        draw_text(canvas, f"power = {format_power(power)}", 16, row_2, _INK)
        draw_text(canvas, f"serving device {scheduled}", 300, row_2, _LINK)

    # Key: the age scale, then the UAV, its path and the link to the served device.
    draw_text(canvas, "age", 16, row_3 - 7, _MUTED)
    bar_left, bar_width, bar_top = 76, 120, row_3 - 7
    for column in range(bar_width):
        fill_rect(
            canvas,
            bar_left + column,
            bar_top,
            bar_left + column + 1,
            bar_top + 14,
            age_color(1 + column / (bar_width - 1) * (max_aoi - 1), max_aoi),
        )
    draw_text(canvas, "1", bar_left - 5, row_3 - 7, _INK, anchor="right")
    draw_text(canvas, f"{max_aoi:g}", bar_left + bar_width + 5, row_3 - 7, _INK)
    _draw_uav(canvas, 272, row_3, 30)
    draw_text(canvas, "UAV", 298, row_3 - 7, _INK)
    draw_line(canvas, 350, row_3, 384, row_3, 3, _PATH)
    draw_text(canvas, "path", 392, row_3 - 7, _INK)
    draw_dashed_line(canvas, 456, row_3, 494, row_3, 3, _LINK, dash=8, gap=5)
    draw_text(canvas, "served", 502, row_3 - 7, _INK)


# ---------------------------------------------------------------------------------------------- human mode
class HumanWindow:
    """A matplotlib window that shows frames (``render_mode="human"``); matplotlib is imported on first use."""

    def __init__(self) -> None:
        self._figure: Any = None
        self._image: Any = None

    def show(self, frame: np.ndarray, fps: float) -> None:
        """
        Show ``frame`` and wait ``1 / fps`` seconds. Without a display (a non-interactive matplotlib
        backend such as Agg) there is no window to draw in and this does nothing, so that headless
        checkers such as Gymnasium's ``check_env`` run; use ``render_mode="rgb_array"`` there.

        :param frame: ``(H, W, 3)`` uint8 image
        :param fps: frames per second
        """
        try:
            import matplotlib
            import matplotlib.pyplot as plt
        except ImportError as error:
            raise DependencyNotInstalled(
                'render_mode="human" shows frames with matplotlib, which is not installed: '
                'pip install "sb3-maml[plots]" (or use render_mode="rgb_array")'
            ) from error
        if not _is_interactive(matplotlib.get_backend()):
            return
        if self._figure is None or not plt.fignum_exists(self._figure.number):
            height, width = frame.shape[:2]
            self._figure = plt.figure("UavAoI-v0", figsize=(width / 100, height / 100), dpi=100)
            axes = self._figure.add_axes((0.0, 0.0, 1.0, 1.0))
            axes.set_axis_off()
            self._image = axes.imshow(frame)
        else:
            self._image.set_data(frame)
        plt.pause(1.0 / fps)

    def close(self) -> None:
        """Close the window, if one is open."""
        if self._figure is not None:
            import matplotlib.pyplot as plt

            plt.close(self._figure)
            self._figure = None
            self._image = None


def _is_interactive(backend: str) -> bool:
    try:
        from matplotlib.backends import BackendFilter, backend_registry

        non_interactive = backend_registry.list_builtin(BackendFilter.NON_INTERACTIVE)
    except ImportError:  # matplotlib < 3.9
        from matplotlib import rcsetup

        non_interactive = getattr(rcsetup, "non_interactive_bk", [])
    return backend.lower() not in {name.lower() for name in non_interactive}
