"""The built-in scenario: procedurally rendered dashcam-like frames with a rare, drifting target.

Every frame is a small RGB road scene holding at most one object. The target, "road_work" (a cone
that turns into a striped barricade), is rare and changes its look from round to round, the way
construction sites keep changing; the other classes keep theirs. Orange cars, hi-vis vests and
orange litter make false positives possible. Nothing is read from disk: everything follows from
the config's seed.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import cv2
import numpy as np

CLASSES = ("road", "vehicle", "pedestrian", "road_work")
TARGET_CLASS = 3

# Separate seed streams, so rounds, the bootstrap set D0 and the test set never share a frame.
_ROUND_STREAM, _BOOTSTRAP_STREAM, _TEST_STREAM = 0, 1, 2
# How often each non-target class fills the time between target tracks in a round.
_BACKGROUND_CLASSES = (0, 1, 2)
_BACKGROUND_SHARE = (0.4, 0.35, 0.25)
_SHIFT = 2  # cv2 fractional bits: coordinates in quarter pixels, so small shapes grow smoothly
_AA = cv2.LINE_AA

Draw = Callable[[np.ndarray, float], None]  # draws one object onto a frame at track progress p


@dataclass(frozen=True)
class ScenarioConfig:
    seed: int = 0
    size: int = 32
    frames_per_round: int = 600
    # Target share of each round's frames; cycled when there are more rounds than entries.
    prevalence: tuple[float, ...] = (0.05, 0.0, 0.10, 0.06, 0.08, 0.12)
    # How far the target's look moves per round (the look runs from 0, D0's, to 1 and then holds).
    drift: float = 0.2
    # The run's length (the built-in source's rounds). The test set does not depend on it.
    rounds: int = 6
    # Objects stay in view for a run of frames, growing as the robot approaches.
    track_length: tuple[int, int] = (4, 10)

    def __post_init__(self) -> None:
        if self.size < 16:
            raise ValueError(f"size must be at least 16 pixels, got {self.size}")
        if self.frames_per_round < 0:
            raise ValueError(f"frames_per_round must be >= 0, got {self.frames_per_round}")
        if not self.prevalence or not all(0.0 <= p <= 1.0 for p in self.prevalence):
            raise ValueError(
                f"prevalence needs at least one share in [0, 1], got {self.prevalence}"
            )
        if self.drift < 0:
            raise ValueError(f"drift must be >= 0, got {self.drift}")
        if self.rounds < 1:
            raise ValueError(f"rounds must be >= 1, got {self.rounds}")
        lo, hi = self.track_length
        if not 1 <= lo <= hi:
            raise ValueError(
                f"track_length must be (min, max) with 1 <= min <= max, got {self.track_length}"
            )


def round_look(cfg: ScenarioConfig, round_index: int) -> float:
    """The target's look in a round: 0 is D0's orange cone; it moves by cfg.drift per round up to 1."""
    return min(1.0, cfg.drift * round_index)


def round_stream(cfg: ScenarioConfig, round_index: int) -> Iterator[tuple[np.ndarray, int]]:
    """The frames of one round in temporal order, with their true labels; the same for the same
    (cfg, round_index) every time."""
    if round_index < 0:
        raise ValueError(f"round_index must be >= 0, got {round_index}")
    rng = _rng(cfg, _ROUND_STREAM, round_index)
    share = cfg.prevalence[round_index % len(cfg.prevalence)]
    look = round_look(cfg, round_index)
    tracks = []
    for cls, length in _track_plan(rng, cfg, share):
        start = rng.uniform(0.0, 0.3)
        end = rng.uniform(0.7, 1.0)
        tracks.append((cls, _jitter(rng, cfg, look), np.linspace(start, end, length)))
    # Track by track, so the first frames flow at once instead of after the whole round.
    for frames, cls in _render_tracks(rng, cfg.size, tracks):
        for frame in frames:
            yield frame, cls


def bootstrap_set(
    cfg: ScenarioConfig, per_class: int = 120, target_count: int = 12
) -> tuple[np.ndarray, np.ndarray]:
    """The cloud's initial dataset D0: plenty of common scenes, a few targets in round 0's look."""
    rng = _rng(cfg, _BOOTSTRAP_STREAM)
    counts = [target_count if c == TARGET_CLASS else per_class for c in range(len(CLASSES))]
    looks = np.zeros(sum(counts))
    return _still_images(rng, cfg, counts, looks)


def look_rounds(cfg: ScenarioConfig) -> int:
    """How many rounds show a look of their own: the look moves by cfg.drift a round up to 1 and
    then holds (6 at the default drift of 0.2)."""
    return 1 if cfg.drift == 0 else math.ceil(round(1.0 / cfg.drift, 9)) + 1


def test_set(cfg: ScenarioConfig, per_class: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """An independent held-out set, balanced over classes, with targets in every look the scenario
    shows. Not in the looks of the run's rounds: then runs of different lengths would be scored on
    different sets, and their F1 could not be compared."""
    rng = _rng(cfg, _TEST_STREAM)
    counts = [per_class] * len(CLASSES)
    rounds = np.arange(per_class * len(CLASSES)) % look_rounds(cfg)  # an even spread of looks
    looks = np.array([round_look(cfg, int(r)) for r in rounds])
    return _still_images(rng, cfg, counts, looks)


test_set.__test__ = False  # a data builder, not a test, though its name starts with "test"


def _rng(cfg: ScenarioConfig, stream: int, index: int = 0) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([cfg.seed, stream, index]))


def _jitter(rng: np.random.Generator, cfg: ScenarioConfig, look: float) -> float:
    # Objects within a round differ a little; a round's mean look stays between its neighbours'.
    return max(0.0, look + rng.normal(0.0, 0.5 * cfg.drift))


def _still_images(
    rng: np.random.Generator, cfg: ScenarioConfig, counts: list[int], looks: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    classes = np.repeat(np.arange(len(CLASSES)), counts)
    tracks = [
        (int(c), _jitter(rng, cfg, float(u)), rng.uniform(0.15, 1.0, size=1))
        for c, u in zip(classes, looks)
    ]
    rendered = list(_render_tracks(rng, cfg.size, tracks))  # one frame per track
    images = [frames for frames, _ in rendered] or [np.empty((0, cfg.size, cfg.size, 3), np.uint8)]
    return np.concatenate(images), np.array([cls for _, cls in rendered], dtype=np.int64)


def _track_plan(
    rng: np.random.Generator, cfg: ScenarioConfig, share: float
) -> list[tuple[int, int]]:
    """(class, length) of each track, in temporal order, covering exactly frames_per_round."""
    n = cfg.frames_per_round
    lo, hi = cfg.track_length
    plan = []
    remaining = int(round(share * n))
    while remaining > 0:
        # Never cut a target track below the minimum: a slight overshoot keeps tracks whole.
        length = max(lo, min(int(rng.integers(lo, hi + 1)), remaining))
        plan.append((TARGET_CLASS, length))
        remaining -= length
    used = sum(length for _, length in plan)
    if used > n:  # only when share is ~1: trim the last track to fit the round
        plan[-1] = (TARGET_CLASS, plan[-1][1] - (used - n))
        used = n
    remaining = n - used
    while remaining > 0:
        length = min(int(rng.integers(lo, hi + 1)), remaining)
        plan.append((int(rng.choice(_BACKGROUND_CLASSES, p=_BACKGROUND_SHARE)), length))
        remaining -= length
    order = rng.permutation(len(plan))
    return [plan[i] for i in order]


@dataclass(frozen=True)
class _Scene:
    size: int
    horizon: float  # y of the horizon
    vanish_x: float  # x where the road meets the horizon

    def place(self, lateral: float, reach: float, p: float) -> tuple[float, float, float]:
        """(x, y of its base, depth) of an object at track progress p: it comes closer, lower in
        the frame and further from the vanishing point as p grows from 0 to 1."""
        depth = 0.15 + reach * p
        y = self.horizon + depth * (self.size - self.horizon)
        return self.vanish_x + lateral * depth * self.size, y, depth


def _render_tracks(
    rng: np.random.Generator, size: int, tracks: list[tuple[int, float, np.ndarray]]
) -> Iterator[tuple[np.ndarray, int]]:
    """Render tracks (class, look, progress per frame): one scene and one object per track. Yields
    each track's frames (uint8, one per progress value) and its class, as soon as they are drawn.

    The random draws keep the order of the earlier whole-round renderer, so that every
    (cfg, round) still gives byte-identical frames (published results depend on them): first
    every track's scene, objects and lighting, then a noise level per frame, then the pixel noise.
    Only the pixel noise is drawn track by track, and a Generator gives the same numbers in
    consecutive slices as in one call. The draws are cheap; the drawing and the lighting, which
    are most of the cost, wait until each track's turn."""
    planned = []
    for cls, look, progress in tracks:
        scene, paint = _background(rng, size)
        draws = _clutter(rng, cls, scene) + _object(rng, cls, look, scene)
        dash_phase = rng.uniform(0, 1)
        # Lighting of the scene: overall brightness, a colour cast and a sideways sun gradient.
        gain = (rng.uniform(0.6, 1.25) * rng.uniform(0.92, 1.08, size=3)).astype(np.float32)
        ramp = np.float32(rng.uniform(-25, 25))
        planned.append((cls, progress, scene, paint, draws, dash_phase, gain, ramp))
    n = sum(len(progress) for _, progress, *_ in planned)
    noise_sigma = rng.uniform(3, 9, size=(n, 1, 1, 1)).astype(np.float32)
    x = np.linspace(-0.5, 0.5, size, dtype=np.float32).reshape(1, 1, size, 1)
    i = 0
    for cls, progress, scene, paint, draws, dash_phase, gain, ramp in planned:
        m = len(progress)
        frames = np.empty((m, size, size, 3), dtype=np.uint8)
        frames[:] = paint()
        for k, p in enumerate(progress):
            _lane_dashes(frames[k], scene, dash_phase + 0.35 * k)
            for draw in draws:
                draw(frames[k], p)
        noise = rng.standard_normal(frames.shape, dtype=np.float32) * noise_sigma[i : i + m]
        lit = frames.astype(np.float32) * gain + ramp * x + noise
        yield np.clip(lit, 0, 255).astype(np.uint8), cls
        i += m


def _background(rng: np.random.Generator, size: int) -> tuple[_Scene, Callable[[], np.ndarray]]:
    """Sky above a horizon, verge on both sides, a grey road narrowing to a vanishing point.
    Returns the scene and a function that paints it: the random draws are made here, the painting
    can wait until the track is played."""
    scene = _Scene(size, rng.uniform(0.28, 0.44) * size, rng.uniform(0.3, 0.7) * size)
    sky = rng.uniform(-25, 25, size=3) + np.array([150, 175, 205])
    sky_gradient = rng.uniform(10, 40)  # lighter toward the horizon
    grass, dirt = np.array([95, 115, 70]), np.array([125, 110, 90])
    verge = rng.uniform(-20, 20, size=3) + (grass if rng.random() < 0.7 else dirt)
    grey = rng.uniform(75, 120)
    road = (grey, grey, grey + rng.uniform(-5, 10))
    half_bottom = rng.uniform(0.5, 0.9) * size

    def paint() -> np.ndarray:
        rows = np.arange(size, dtype=np.float32)[:, None, None]
        sky_rows = sky + (rows / scene.horizon) * sky_gradient
        verge_rows = verge * (0.8 + 0.3 * (rows - scene.horizon) / size)
        column = np.where(rows < scene.horizon, sky_rows, verge_rows).clip(0, 255).astype(np.uint8)
        img = np.repeat(column, size, axis=1)
        x, y = scene.vanish_x, scene.horizon
        poly = [(x - 0.5, y), (x + 0.5, y), (x + half_bottom, size), (x - half_bottom, size)]
        cv2.fillPoly(img, [_pts(poly)], _colour(road), _AA, _SHIFT)
        return img

    return scene, paint


def _lane_dashes(img: np.ndarray, scene: _Scene, phase: float) -> None:
    # Dashes slide toward the camera from frame to frame, as they would when driving.
    for k in range(3):
        t0 = ((phase + k / 3) % 1.0) ** 2
        t1 = min(1.0, t0 + 0.12 * (0.3 + t0))
        y0 = scene.horizon + t0 * (scene.size - scene.horizon)
        y1 = scene.horizon + t1 * (scene.size - scene.horizon)
        cv2.line(
            img, _pt(scene.vanish_x, y0), _pt(scene.vanish_x, y1), (215, 215, 205), 1, _AA, _SHIFT
        )


def _object(rng: np.random.Generator, cls: int, look: float, scene: _Scene) -> list[Draw]:
    if cls == 0:
        return []
    lateral = rng.uniform(-0.6, 0.6)
    reach = rng.uniform(0.55, 0.85)
    scale = rng.uniform(0.8, 1.2) * scene.size
    if cls == 1:
        return [_vehicle(rng, scene, lateral * 0.5, reach, scale)]  # cars keep to the road
    if cls == 2:
        return [_pedestrian(rng, scene, lateral, reach, scale)]
    return [_road_work(rng, look, scene, lateral, reach, scale)]


def _vehicle(
    rng: np.random.Generator, scene: _Scene, lateral: float, reach: float, scale: float
) -> Draw:
    palette = [
        (200, 200, 205),
        (60, 60, 65),
        (30, 30, 35),
        (40, 70, 150),
        (160, 30, 30),
        (140, 140, 150),
    ]
    if rng.random() < 0.2:  # taxis and orange vans are the false positives to expect
        base = (230, rng.uniform(110, 190), 30)
    else:
        base = palette[rng.integers(len(palette))]
    body = _colour(np.array(base) + rng.uniform(-15, 15, size=3))
    aspect = rng.uniform(1.3, 1.8)

    def draw(img: np.ndarray, p: float) -> None:
        x, y, depth = scene.place(lateral, reach, p)
        h = 0.42 * scale * depth
        w = h * aspect
        _rect(img, x - w / 2, y - 0.65 * h, x + w / 2, y - 0.1 * h, body)
        _rect(img, x - 0.35 * w, y - h, x + 0.35 * w, y - 0.6 * h, body)
        _rect(
            img, x - 0.3 * w, y - 0.92 * h, x + 0.3 * w, y - 0.66 * h, (35, 45, 60)
        )  # rear window
        for side in (-1, 1):
            wheel, light = x + side * 0.42 * w, x + side * 0.44 * w
            _rect(img, wheel - 0.1 * w, y - 0.15 * h, wheel + 0.1 * w, y, (20, 20, 20))
            _rect(
                img, light - 0.05 * w, y - 0.55 * h, light + 0.05 * w, y - 0.45 * h, (200, 20, 20)
            )

    return draw


def _pedestrian(
    rng: np.random.Generator, scene: _Scene, lateral: float, reach: float, scale: float
) -> Draw:
    hi_vis = rng.random() < 0.3  # a road worker: an orange-to-yellow vest with reflective bands
    if hi_vis:
        shirt = _colour((240, rng.uniform(100, 210), 20))
    else:
        shirt = _colour(rng.uniform(20, 220, size=3))
    skin = _colour(np.array([200, 160, 130]) * rng.uniform(0.5, 1.05))
    legs = _colour(rng.uniform(20, 90, size=3))
    slim = rng.uniform(0.2, 0.3)

    def draw(img: np.ndarray, p: float) -> None:
        x, y, depth = scene.place(lateral, reach, p)
        h = 0.6 * scale * depth
        w = h * slim
        _rect(img, x - 0.4 * w, y - 0.45 * h, x - 0.05 * w, y, legs)
        _rect(img, x + 0.05 * w, y - 0.45 * h, x + 0.4 * w, y, legs)
        _rect(img, x - w / 2, y - 0.82 * h, x + w / 2, y - 0.42 * h, shirt)
        if hi_vis:
            _rect(img, x - w / 2, y - 0.66 * h, x + w / 2, y - 0.58 * h, (235, 235, 235))
        cv2.circle(
            img, _pt(x, y - 0.9 * h), max(1, round(0.1 * h * (1 << _SHIFT))), skin, -1, _AA, _SHIFT
        )

    return draw


def _road_work(
    rng: np.random.Generator, look: float, scene: _Scene, lateral: float, reach: float, scale: float
) -> Draw:
    """The target. look 0: a plain orange cone. As look grows it turns yellow, white stripes
    appear, its top widens into a barricade board and it grows a little."""
    u = look
    body = np.array([240 - 5 * u, 110 + 95 * u, 20 + 10 * u]) + rng.uniform(-15, 15, size=3)
    stripe_alpha = float(np.clip(u, 0.0, 1.0))
    stripe = _colour((1 - stripe_alpha) * body + stripe_alpha * np.array([235, 235, 235]))
    body = _colour(body)
    top = float(np.clip(0.1 + 0.8 * u, 0.1, 1.0))  # top width as a share of the base
    tall = float(np.clip(1.7 - 0.8 * u, 0.7, 1.7))  # height over base width
    grow = 1.0 + 0.2 * min(u, 1.5)

    def draw(img: np.ndarray, p: float) -> None:
        x, y, depth = scene.place(lateral, reach, p)
        h = 0.4 * scale * depth * grow
        half = h / tall / 2

        def edges(f: float) -> tuple[float, float]:  # left and right x at height fraction f
            w = half * (1 - f) + half * top * f
            return x - w, x + w

        (top_left, top_right) = edges(1.0)
        cv2.fillPoly(
            img,
            [_pts([(x - half, y), (x + half, y), (top_right, y - h), (top_left, y - h)])],
            body,
            _AA,
            _SHIFT,
        )
        if stripe_alpha > 0:
            for f0 in (0.25, 0.6):
                f1 = f0 + 0.17
                (l0, r0), (l1, r1) = edges(f0), edges(f1)
                band = [(l0, y - f0 * h), (r0, y - f0 * h), (r1, y - f1 * h), (l1, y - f1 * h)]
                cv2.fillPoly(img, [_pts(band)], stripe, _AA, _SHIFT)

    return draw


def _clutter(rng: np.random.Generator, cls: int, scene: _Scene) -> list[Draw]:
    """Roadside things that are no class of their own: poles in any scene, and orange litter
    (a warm blob that resembles a distant cone) in empty road scenes."""
    extras: list[Draw] = []
    if rng.random() < 0.3:
        pole_lateral = rng.choice([-1, 1]) * rng.uniform(0.7, 1.1)
        pole_reach = rng.uniform(0.4, 0.8)
        shade = _colour([rng.uniform(60, 160)] * 3)

        def pole(img: np.ndarray, p: float) -> None:
            x, y, depth = scene.place(pole_lateral, pole_reach, p)
            half, height = 0.02 * scene.size * depth, 0.9 * scene.size * depth
            _rect(img, x - half, y - height, x + half, y, shade)

        extras.append(pole)
    if cls == 0 and rng.random() < 0.35:
        litter_lateral = rng.uniform(-0.6, 0.6)
        litter_reach = rng.uniform(0.4, 0.8)
        warm = _colour((rng.uniform(180, 240), rng.uniform(80, 150), rng.uniform(20, 60)))
        flat = rng.uniform(0.3, 0.7)

        def litter(img: np.ndarray, p: float) -> None:
            x, y, depth = scene.place(litter_lateral, litter_reach, p)
            r = 0.12 * scene.size * depth
            axes = (max(1, int(r * (1 << _SHIFT))), max(1, int(r * flat * (1 << _SHIFT))))
            cv2.ellipse(img, _pt(x, y - r * flat), axes, 0, 0, 360, warm, -1, _AA, _SHIFT)

        extras.append(litter)
    return extras


def _colour(rgb) -> tuple[float, float, float]:
    r, g, b = np.clip(np.asarray(rgb, dtype=np.float64), 0, 255)
    return float(r), float(g), float(b)


def _rect(
    img: np.ndarray, x0: float, y0: float, x1: float, y1: float, colour: tuple[float, float, float]
) -> None:
    cv2.fillPoly(img, [_pts([(x0, y0), (x1, y0), (x1, y1), (x0, y1)])], colour, _AA, _SHIFT)


def _pt(x: float, y: float) -> tuple[int, int]:
    return round(x * (1 << _SHIFT)), round(y * (1 << _SHIFT))


def _pts(points: list[tuple[float, float]]) -> np.ndarray:
    return np.round(np.asarray(points, dtype=np.float64) * (1 << _SHIFT)).astype(np.int32)
