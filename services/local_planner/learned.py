"""Learned local planners: the local CNP (``cnp-local``) and the FFNN baseline (``ffnn-local``).

Both map the robot's view to a world-frame velocity (vx, vy), driving straight at the goal (no
global planner). What they see, the input features and the agent set, is
:mod:`services.local_planner.inputs`; the features each checkpoint reads are listed in it.

The CNP is conditioned on a fixed context set (random (input, velocity) pairs from the whole
training set, stored in the checkpoint): context drawn from the same demonstration makes the
decoder lean on it and fail in closed loop. With a fixed context the representation r is a
constant, so at load time r, the input normalisation and the decoder's first layer are folded
into one affine map and ``step()`` is a small numpy MLP. The planners read their checkpoints with
``shared.checkpoint_file`` (no torch: the process that drives the robot stays small); only
``cnp-local`` loads torch, once, to encode its stored context as it was trained.

``step()`` always returns a finite twist with speed <= ``max_speed`` and keeps no state between
steps but the last view's time (the ``period`` feature's control period); the model's sigma (m/s)
and the largest normalised input |z| of the last step are kept in ``last_sigma`` and
``last_input_z`` for extrapolation detection
(services.local_planner.fallback). Sigma alone is a weak signal: it collapses for inputs far
outside the data, which |z| flags.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np

from services.local_planner.inputs import (
    AGENT_SCALES,
    AGENT_TOKEN,
    FEATURES,
    agent_tokens,
    features,
    in_dim,
    view_features,
)
from shared import polyline
from shared.checkpoint_file import CheckpointData, CheckpointError, linears, read_checkpoint
from shared.episode import DEFAULT_DT
from shared.planning import ControlPeriod, Twist, WorldView

ROLE = "local"
OUTPUTS = ("vx", "vy")
MAX_SPEED = 0.8
WEIGHTS = Path(__file__).resolve().parent / "weights"
DEFAULT_WEIGHTS = {"cnp": WEIGHTS / "cnp.pt", "ffnn": WEIGHTS / "ffnn.pt"}


def limited_twist(mean: np.ndarray, max_speed: float) -> Twist:
    """A model's (vx, vy) as a twist: zero if not finite, scaled down to ``max_speed`` if faster."""
    vx, vy = float(mean[0]), float(mean[1])
    if not (math.isfinite(vx) and math.isfinite(vy)):
        return Twist(0.0, 0.0, 0.0)
    speed = math.hypot(vx, vy)
    if speed > max_speed:
        vx, vy = vx * max_speed / speed, vy * max_speed / speed
    return Twist(vx, vy, 0.0)


def context_digest(context_u: list, context_y: list) -> str:
    """SHA-256 of the stored context set (the weights checksum does not cover meta)."""
    data = np.asarray(context_u, dtype=np.float64).tobytes() + np.asarray(context_y, dtype=np.float64).tobytes()
    return hashlib.sha256(data).hexdigest()


def check_local(checkpoint: CheckpointData, path: str | Path) -> tuple[str, ...]:
    """Validate a local checkpoint's features and shapes; returns its feature names."""
    names = checkpoint.meta.get("features")
    if not isinstance(names, (list, tuple)) or not names or any(n not in FEATURES for n in names):
        raise CheckpointError(f"{path}: meta.features {names!r} is not a list of {list(FEATURES)}")
    width, out_dim = checkpoint.config["in_dim"], checkpoint.config["out_dim"]
    if width != in_dim(names):
        raise CheckpointError(f"{path}: in_dim {width} does not match features {list(names)} "
                              f"({in_dim(names)} inputs)")
    if out_dim != len(OUTPUTS):
        raise CheckpointError(f"{path}: out_dim {out_dim}, a local planner outputs {len(OUTPUTS)} (vx, vy)")
    if checkpoint.kind == "cnp":
        u, y = checkpoint.meta.get("context_u"), checkpoint.meta.get("context_y")
        try:
            u, y = np.asarray(u, dtype=np.float64), np.asarray(y, dtype=np.float64)
        except (TypeError, ValueError):
            raise CheckpointError(f"{path}: meta.context_u/context_y are not numeric arrays") from None
        if u.ndim != 2 or u.shape[1] != width or y.shape != (len(u), out_dim) or not len(u):
            raise CheckpointError(f"{path}: context set shapes {u.shape}, {y.shape} do not match the model")
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
            raise CheckpointError(f"{path}: context set holds non-finite values")
        if checkpoint.meta.get("context_sha256") != context_digest(u, y):
            raise CheckpointError(f"{path}: context set checksum mismatch: the file is corrupted")
    return tuple(names)


class LearnedLocalPlanner:
    """A learned local planner core (:class:`shared.planning.LocalPlanner`), CNP or FFNN."""

    kind = ""
    name = ""

    def __init__(self, checkpoint: str | Path | None = None, max_speed: float | None = None):
        path = Path(checkpoint) if checkpoint is not None else DEFAULT_WEIGHTS[self.kind]
        self.path = path
        self.checkpoint = read_checkpoint(path, role=ROLE, kind=self.kind)
        self.features = check_local(self.checkpoint, path)
        self.max_speed = float(max_speed if max_speed is not None else self.checkpoint.meta.get("max_speed", MAX_SPEED))
        norm = self.checkpoint.normaliser
        self._u_mean, self._u_std = np.array(norm.u_mean), np.array(norm.u_std)
        self._y_mean, self._y_std = np.array(norm.y_mean), np.array(norm.y_std)
        layers = self._layers()
        weight, bias = layers[0]
        self._layers_np = [(weight / self._u_std, bias - (weight / self._u_std) @ self._u_mean), *layers[1:]]
        self.reset()

    def _layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The network as affine layers on the normalised input (ReLU between them)."""
        raise NotImplementedError

    def reset(self) -> None:
        self.last_sigma = np.full(2, math.nan)
        self.last_input_z = math.nan
        self.period = ControlPeriod(DEFAULT_DT)

    def predict(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raw model output for one input row: mean (vx, vy) and sigma (m/s; NaN for the FFNN)."""
        h = u
        last = len(self._layers_np) - 1
        for i, (weight, bias) in enumerate(self._layers_np):
            h = weight @ h + bias
            if i < last:
                np.maximum(h, 0.0, out=h)
        return self._output(h)

    def _output(self, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def step(self, view: WorldView) -> Twist:
        """One control tick: the world-frame velocity for ``view`` (finite, speed-limited)."""
        u = view_features(view, self.features, self.period(view.time))
        if not np.all(np.isfinite(u)):
            self.last_sigma, self.last_input_z = np.full(2, math.inf), math.inf
            return Twist(0.0, 0.0, 0.0)
        self.last_input_z = float(np.max(np.abs((u - self._u_mean) / self._u_std)))
        mean, self.last_sigma = self.predict(u)
        return limited_twist(mean, self.max_speed)


class CNPLocalPlanner(LearnedLocalPlanner):
    """The local CNP conditioned on its stored context set; r is precomputed at load."""

    kind = "cnp"
    name = "cnp-local"

    def _layers(self):
        import torch

        from shared.model import load_checkpoint
        trained = load_checkpoint(self.path, role=ROLE, kind=self.kind)
        norm = trained.normaliser
        u = torch.tensor(self.checkpoint.meta["context_u"], dtype=torch.float32)
        y = torch.tensor(self.checkpoint.meta["context_y"], dtype=torch.float32)
        with torch.no_grad():
            self.r = trained.model.encode(norm.u(u)[None], norm.y(y)[None])[0].double().numpy()
        config = self.checkpoint.config
        latent = int(config["latent"])
        layers = linears(self.checkpoint, "decoder", self.path, latent + int(config["in_dim"]), 2 * len(OUTPUTS))
        weight, bias = layers[0]
        self._sigma_floor = float(config["sigma_floor"])
        return [(weight[:, latent:], bias + weight[:, :latent] @ self.r), *layers[1:]]

    def _output(self, h):
        mean, raw = h[:2], h[2:]
        softplus = np.logaddexp(0.0, raw)
        return mean * self._y_std + self._y_mean, (self._sigma_floor + softplus) * self._y_std


class FFNNLocalPlanner(LearnedLocalPlanner):
    """The paper's 5-layer FFNN baseline (no context, no sigma)."""

    kind = "ffnn"
    name = "ffnn-local"

    def _layers(self):
        return linears(self.checkpoint, "net", self.path, int(self.checkpoint.config["in_dim"]), len(OUTPUTS))

    def _output(self, h):
        return h * self._y_std + self._y_mean, np.full(2, math.nan)


PATH_CONTEXT_SPACING = 0.5
"""m between the path points that condition ``cnp-path``, the first one this far ahead."""
PATH_CONTEXT_POINTS = 6
"""How many path points condition ``cnp-path`` (0.5 m to 3 m ahead)."""
TANGENT_CHORD = 0.25
"""m before and after a path point between which its tangent is taken (:func:`shared.polyline.tangents`): about
two segments of a 101-point global path over a 13 m route."""
STOP_DECEL = 0.5
"""m/s^2 of the arrival profile of the path velocities (the SFM expert's ``stop_decel``)."""


def path_velocities(points: np.ndarray, tangents: np.ndarray, goal: np.ndarray,
                    max_speed: float = MAX_SPEED, stop_decel: float = STOP_DECEL) -> np.ndarray:
    """Velocity along a path at its points (..., 2): the tangent times the expert's speed profile
    min(max_speed, sqrt(2 stop_decel d)), d the distance to the goal."""
    distance = np.hypot(*np.moveaxis(np.asarray(goal) - points, -1, 0))
    return tangents * np.minimum(max_speed, np.sqrt(2.0 * stop_decel * distance))[..., None]


def path_context(path: np.ndarray | None, robot: np.ndarray, goal: np.ndarray, discs: np.ndarray,
                 names: tuple[str, ...] | list[str], room, spacing: float = PATH_CONTEXT_SPACING,
                 count: int = PATH_CONTEXT_POINTS, max_speed: float = MAX_SPEED,
                 stop_decel: float = STOP_DECEL, period: float = DEFAULT_DT) -> tuple[np.ndarray, np.ndarray]:
    """The context set of ``cnp-path`` at run time: for each path point ``spacing``, 2 ``spacing``,
    ... ahead of the robot's projection (up to ``count``, none beyond the path's end), the
    observation the robot would have there (:func:`features`, same goal, discs and room) and the
    velocity along the path there. (n, in_dim), (n, 2); n = 0 without a path."""
    width = in_dim(names)
    if path is None or len(path) < 2:
        return np.zeros((0, width)), np.zeros((0, 2))
    path = np.asarray(path, dtype=np.float64).reshape(-1, 2)
    s = polyline.arc_length(path)
    query = polyline.project(path, np.asarray(robot, dtype=np.float64)[:2], s, floor=1e-18).arc \
        + spacing * np.arange(1, count + 1)
    query = query[query <= s[-1]]
    if not len(query):
        return np.zeros((0, width)), np.zeros((0, 2))
    points, tangents = polyline.along(path, s, query), polyline.tangents(path, s, query, TANGENT_CHORD)
    rows = np.zeros((len(points), 6))
    rows[:, :2] = points
    discs = np.broadcast_to(np.asarray(discs, dtype=np.float64).reshape(1, -1, 5), (len(points), len(discs), 5))
    u = features(rows, np.broadcast_to(goal, (len(points), 2)), discs, names, room, period)
    return u, path_velocities(points, tangents, goal, max_speed, stop_decel)


def check_path_local(checkpoint: CheckpointData, path: str | Path) -> tuple[str, ...]:
    """Validate a ``cnp-path`` checkpoint (features, shapes, its path-context settings); returns its features."""
    names = checkpoint.meta.get("features")
    if not isinstance(names, (list, tuple)) or not names or any(n not in FEATURES for n in names):
        raise CheckpointError(f"{path}: meta.features {names!r} is not a list of {list(FEATURES)}")
    if checkpoint.kind != "cnp" or checkpoint.meta.get("planner") != "cnp-path":
        raise CheckpointError(f"{path}: meta.planner {checkpoint.meta.get('planner')!r} is not a 'cnp-path' CNP")
    width, out_dim = checkpoint.config["in_dim"], checkpoint.config["out_dim"]
    if width != in_dim(names) or out_dim != len(OUTPUTS):
        raise CheckpointError(f"{path}: in_dim/out_dim {width}/{out_dim} do not match features "
                              f"{list(names)} and outputs {list(OUTPUTS)}")
    low, high = checkpoint.meta.get("input_low"), checkpoint.meta.get("input_high")
    if low is not None or high is not None:
        try:
            low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
        except (TypeError, ValueError):
            raise CheckpointError(f"{path}: meta.input_low/input_high are not numeric arrays") from None
        if low.shape != (width,) or high.shape != (width,) or not np.all(low <= high):
            raise CheckpointError(f"{path}: meta.input_low/input_high must be {width} bounds with low <= high")
    for key in ("context_spacing", "context_points", "stop_decel"):
        value = checkpoint.meta.get(key)
        if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise CheckpointError(f"{path}: meta.{key} {value!r} is not a positive number")
    return tuple(names)


class PathContextPlanner:
    """What the planners conditioned on the global path share (``cnp-path`` and ``cnp-crowd``'s
    two heads): the normaliser and input range of their checkpoint, the per-tick inputs (the view's
    features and :func:`path_context`), the context encoder and the diagnostics the guard reads."""

    def _load_inputs(self, meta: dict) -> None:
        """The normaliser, training input range and path-context options of ``self.checkpoint``."""
        self.spacing, self.count = float(meta["context_spacing"]), int(meta["context_points"])
        self.stop_decel = float(meta["stop_decel"])
        norm = self.checkpoint.normaliser
        self._u_mean, self._u_std = np.array(norm.u_mean), np.array(norm.u_std)
        self._y_mean, self._y_std = np.array(norm.y_mean), np.array(norm.y_std)
        ranged = "input_low" in meta and "input_high" in meta
        self._low = np.array(meta["input_low"], dtype=np.float64) if ranged else None
        self._high = np.array(meta["input_high"], dtype=np.float64) if ranged else None

    def reset(self) -> None:
        self.last_sigma = np.full(2, math.nan)
        self.last_input_z = math.nan
        self.last_support_gap = math.nan
        self.last_context = 0
        self.last_agents = 0
        self.period = ControlPeriod(DEFAULT_DT)

    def support_gap(self, u: np.ndarray) -> float:
        """How far ``u`` lies outside the training inputs' range, in standard deviations of the
        input furthest out (0 inside; NaN for a checkpoint without ``input_low``/``input_high``)."""
        if self._low is None:
            return math.nan
        outside = np.maximum(self._low - u, u - self._high) / self._u_std
        return float(max(0.0, outside.max()))

    @staticmethod
    def _mlp(layers, h: np.ndarray) -> np.ndarray:
        for i, (weight, bias) in enumerate(layers):
            h = h @ weight.T + bias
            if i < len(layers) - 1:
                h = np.maximum(h, 0.0)
        return h

    def represent(self, context_u: np.ndarray, context_y: np.ndarray) -> np.ndarray:
        """r (latent,) of a context set in physical units; zeros for an empty one."""
        if not len(context_u):
            return np.zeros(self._latent)
        z = np.concatenate([(context_u - self._u_mean) / self._u_std, (context_y - self._y_mean) / self._y_std], 1)
        return self._mlp(self._encoder, z).mean(axis=0)

    def observe(self, view: WorldView, context_speed: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The tick's input row u and its path context (points with velocities at ``context_speed``,
        the finite ones), with ``last_context``, ``last_input_z`` and ``last_support_gap`` set; None
        (the diagnostics infinite) when u is not finite."""
        period = self.period(view.time)
        u = view_features(view, self.features, period)
        robot = np.asarray(view.robot, dtype=np.float64).reshape(6)
        context_u, context_y = path_context(view.path, robot, np.asarray(view.goal, dtype=np.float64).reshape(2),
                                            view.discs(), self.features, view.room, self.spacing,
                                            self.count, context_speed, self.stop_decel, period)
        keep = np.all(np.isfinite(context_u), axis=1) & np.all(np.isfinite(context_y), axis=1)
        context_u, context_y = context_u[keep], context_y[keep]
        self.last_context = len(context_u)
        if not np.all(np.isfinite(u)):
            self.last_sigma, self.last_input_z, self.last_support_gap = np.full(2, math.inf), math.inf, math.inf
            return None
        self.last_input_z = float(np.max(np.abs((u - self._u_mean) / self._u_std)))
        self.last_support_gap = self.support_gap(u)
        return u, context_u, context_y


class PathCNPLocalPlanner(PathContextPlanner):
    """The local CNP conditioned at run time on the global path (``cnp-path``).

    Each step the context is :func:`path_context` of the view's path, so r says which way round
    the path goes and one network follows either side. Without a path (or past its end) the
    context is empty and r is 0, which training also shows it (context dropout): the model then
    drives towards the goal. A checkpoint whose CNP has an agent set (``agent_dim``) also sees
    every disc within :data:`AGENT_RANGE` with its velocity (:func:`agent_tokens`), pooled
    permutation-invariantly (``last_agents`` counts them). Same output rules and
    ``last_sigma``/``last_input_z`` as :class:`LearnedLocalPlanner`; no state between steps but the
    last view's time.
    """

    kind = "cnp"
    name = "cnp-path"

    def __init__(self, checkpoint: str | Path | None = None, max_speed: float | None = None):
        path = Path(checkpoint) if checkpoint is not None else WEIGHTS / "cnp_path.pt"
        self.checkpoint = read_checkpoint(path, role=ROLE, kind=self.kind)
        self.features = check_path_local(self.checkpoint, path)
        meta = self.checkpoint.meta
        self.max_speed = float(max_speed if max_speed is not None else meta.get("max_speed", MAX_SPEED))
        self._load_inputs(meta)
        config = self.checkpoint.config
        self._latent, self._sigma_floor = int(config.get("latent", 128)), float(config.get("sigma_floor", 0.01))
        width, out_dim, agent_dim = int(config["in_dim"]), int(config["out_dim"]), int(config.get("agent_dim", 0))
        agent_width = 2 * int(config.get("agent_latent", 64)) if agent_dim else 0
        self._encoder = linears(self.checkpoint, "encoder", path, width + out_dim, self._latent)
        self.components = int(config.get("components", 1))
        self._decoder = linears(self.checkpoint, "decoder", path, self._latent + agent_width + width,
                                2 * out_dim * self.components + (self.components if self.components > 1 else 0))
        self._agents = (linears(self.checkpoint, "agents", path, agent_dim, int(config.get("agent_latent", 64)))
                        if agent_dim else None)
        self.agent_token = tuple(meta.get("agent_token", AGENT_TOKEN))
        if agent_dim and (len(self.agent_token) != agent_dim or any(n not in AGENT_SCALES for n in self.agent_token)):
            raise CheckpointError(f"{path}: meta.agent_token {list(self.agent_token)} is not {agent_dim} of "
                                  f"{list(AGENT_SCALES)}")
        self.reset()

    def pool_agents(self, view: WorldView) -> np.ndarray:
        """The pooled agent set of ``view`` (max and mean of the tokens' features); empty without agents."""
        if self._agents is None:
            return np.zeros(0)
        tokens, mask = agent_tokens(view.robot, view.obstacles, view.pedestrians, goal=view.goal,
                                    names=self.agent_token, max_speed=self.max_speed)
        self.last_agents = int(mask.sum())
        h = np.maximum(self._mlp(self._agents, tokens[0][mask[0]]), 0.0)
        if not len(h):
            return np.zeros(2 * self._agents[-1][0].shape[0])
        return np.concatenate([h.max(axis=0), h.mean(axis=0)])

    def predict(self, u: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean (vx, vy) and sigma (m/s) for one input row given r (the path's, then the pooled
        agents'): the most probable component's, for a mixture."""
        out = self._mlp(self._decoder, np.concatenate([r, (u - self._u_mean) / self._u_std]))
        k = self.components
        best = int(np.argmax(out[4 * k:])) if k > 1 else 0
        mean, raw = out[2 * best:2 * best + 2], out[2 * k + 2 * best:2 * k + 2 * best + 2]
        return mean * self._y_std + self._y_mean, (self._sigma_floor + np.logaddexp(0.0, raw)) * self._y_std

    def step(self, view: WorldView) -> Twist:
        """One control tick: the world-frame velocity for ``view`` (finite, speed-limited)."""
        observed = self.observe(view, self.max_speed)
        if observed is None:
            return Twist(0.0, 0.0, 0.0)
        u, context_u, context_y = observed
        r = np.concatenate([self.represent(context_u, context_y), self.pool_agents(view)])
        mean, self.last_sigma = self.predict(u, r)
        return limited_twist(mean, self.max_speed)


class CrowdCNPLocalPlanner(PathCNPLocalPlanner):
    """``cnp-crowd``: the path-conditioned local CNP that also sees every agent near the robot with
    its velocity (a ``crowd-local`` checkpoint, trained on the velocity-obstacle expert ``vo``)."""

    name = "cnp-crowd"

    def __init__(self, checkpoint: str | Path | None = None, max_speed: float | None = None):
        path = Path(checkpoint) if checkpoint is not None else WEIGHTS / "cnp_crowd.pt"
        super().__init__(path, max_speed)
        if self._agents is None:
            raise CheckpointError(f"{path}: a cnp-crowd checkpoint needs an agent set (train crowd-local)")
