"""Pictures of the toy car track: road, lane, reference path, start and goal, trails and the car (PIL)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from sb3_dcrl.envs.toy_car.dynamics import ToyCarConfig, reference_path


class TrackRenderer:
    """Draws the track (road, lane, reference path, start and goal), trails and the car with PIL.

    :param config: task constants
    :param pixels_per_metre: scale of the picture
    :param supersample: drawn this many times larger, then downsampled (anti-aliasing)
    """

    def __init__(self, config: ToyCarConfig, pixels_per_metre: float = 50.0, supersample: int = 3) -> None:
        self.config = config
        self.path = reference_path(config)
        self.scale = pixels_per_metre * supersample
        self.supersample = supersample
        margin = config.road_half_width + 0.5
        self.x_min, self.x_max = -1.0, config.goal_x + 1.0
        self.y_min, self.y_max = -abs(config.amplitude) - margin, abs(config.amplitude) + margin
        self.size = (round((self.x_max - self.x_min) * pixels_per_metre), round((self.y_max - self.y_min) * pixels_per_metre))

    def _px(self, x: np.ndarray, y: np.ndarray) -> list[tuple[float, float]]:
        u = (np.asarray(x) - self.x_min) * self.scale
        w = (self.y_max - np.asarray(y)) * self.scale
        return list(zip(u.tolist(), w.tolist(), strict=True))

    def _edge(self, offset: float, s_from: float, s_to: float) -> list[tuple[float, float]]:
        s = np.linspace(s_from, s_to, 400)
        x, y, _ = self.path.world_pose(s, np.full_like(s, offset), np.zeros_like(s))
        return self._px(x, y)

    def draw(
        self,
        trails: Sequence[tuple[np.ndarray, tuple[int, int, int]]] = (),
        car: tuple[float, float, float] | None = None,
        car_color: tuple[int, int, int] | None = None,
        legend: Sequence[tuple[str, tuple[int, int, int]]] = (),
    ) -> np.ndarray:
        """The picture as an ``(H, W, 3)`` uint8 array.

        :param trails: ``(xy, rgb)`` pairs, ``xy`` an ``(n, 2)`` array of world positions
        :param car: path-frame pose ``(s, e, ψ)`` of the car to draw, if any
        :param car_color: colour of the car (default blue)
        :param legend: ``(text, rgb)`` entries written in the top-left corner
        """
        from PIL import Image, ImageDraw, ImageFont

        cfg = self.config
        big = (self.size[0] * self.supersample, self.size[1] * self.supersample)
        image = Image.new("RGB", big, (122, 168, 96))
        draw = ImageDraw.Draw(image)
        x_lo = float(np.interp(self.x_min, self.path.x_table, self.path.s_table))
        x_hi = float(np.interp(self.x_max, self.path.x_table, self.path.s_table))
        road = self._edge(cfg.road_half_width, x_lo, x_hi) + self._edge(-cfg.road_half_width, x_hi, x_lo)
        draw.polygon(road, fill=(150, 150, 150))
        lane = self._edge(cfg.lane_half_width, x_lo, x_hi) + self._edge(-cfg.lane_half_width, x_hi, x_lo)
        draw.polygon(lane, fill=(95, 95, 95))
        width = max(1, self.supersample)
        for offset in (cfg.lane_half_width, -cfg.lane_half_width):
            draw.line(self._edge(offset, x_lo, x_hi), fill=(245, 245, 245), width=width)
        for offset in (cfg.road_half_width, -cfg.road_half_width):
            draw.line(self._edge(offset, x_lo, x_hi), fill=(60, 60, 60), width=width)
        centre = self._edge(0.0, x_lo, x_hi)
        for i in range(0, len(centre) - 1, 8):  # dashed centre line
            draw.line(centre[i : i + 4], fill=(240, 200, 40), width=width)
        for s_line, color in ((0.0, (255, 255, 255)), (self.path.s_goal, (230, 40, 160))):
            xs, ys, _ = self.path.world_pose(
                np.array([s_line, s_line]), np.array([-cfg.road_half_width, cfg.road_half_width]), np.zeros(2)
            )
            draw.line(self._px(xs, ys), fill=color, width=3 * width)
        for xy, rgb in trails:
            xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
            if len(xy) > 1:
                draw.line(self._px(xy[:, 0], xy[:, 1]), fill=tuple(rgb), width=width, joint="curve")
        if car is not None:
            s, e, psi = (np.array([float(v)]) for v in car)
            x, y, heading = (float(a[0]) for a in self.path.world_pose(s, e, psi))
            half_l, half_w = 0.6 * cfg.wheelbase, 0.25
            c, sn = math.cos(heading), math.sin(heading)
            corners = [(half_l, half_w), (half_l, -half_w), (-half_l, -half_w), (-half_l, half_w)]
            px = self._px(
                np.array([x + c * a - sn * b for a, b in corners]), np.array([y + sn * a + c * b for a, b in corners])
            )
            draw.polygon(px, fill=car_color or (30, 80, 220), outline=(0, 0, 0))
        if legend:
            font = ImageFont.load_default(size=0.25 * self.scale)
            for i, (text, rgb) in enumerate(legend):
                y0 = (0.15 + 0.35 * i) * self.scale
                draw.rectangle([0.15 * self.scale, y0, 0.45 * self.scale, y0 + 0.2 * self.scale], fill=tuple(rgb))
                draw.text((0.55 * self.scale, y0 - 0.02 * self.scale), text, fill=(255, 255, 255), font=font)
        image = image.resize(self.size, Image.Resampling.LANCZOS)
        return np.asarray(image, dtype=np.uint8)
