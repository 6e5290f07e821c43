"""Type stubs of ``visionnet_py``: VisionNet motion prediction (Rust engine, numpy in and out).

Shapes: ``N`` agents (each a target), ``T_obs`` observed steps (8), ``T`` future steps (12),
``H = W = grid`` cells, ``P`` (target, agent) pairs inside a target's grid. Every array
argument must be a numpy array of the stated dtype and shape (any memory layout: strided
views such as ``pos[:, :8]`` are copied where needed), non-empty and finite, positions within
the CLI's bound ``|x|, |y| <= 1e7`` m; otherwise a ``ValueError`` says what was expected.
A missing file raises ``OSError`` (``FileNotFoundError``). Heavy work runs with the GIL released.
"""

import os
from collections.abc import Mapping, Sequence
from typing import Any, Literal, overload

import numpy as np
import numpy.typing as npt

__version__: str

PathLike = str | os.PathLike[str]
FloatArray = npt.NDArray[np.float64] | npt.NDArray[np.float32]
Widths = float | FloatArray | None

class Model:
    """A VisionNet model: weights, config, and a thread pool of its own.

    Args:
        weights: Path of a safetensors weights file (SPEC §8). ``None`` uses the
            ``visionnet-compact`` weights compiled into the module.
        threads: Worker threads of the model's pool. ``None`` reads ``RAYON_NUM_THREADS``,
            else uses every CPU.

    Raises:
        OSError: The weights file cannot be read.
        ValueError: The file is not a VisionNet weights file (a missing, extra or misshapen
            tensor is named), or ``threads`` is 0.
    """

    def __init__(self, weights: PathLike | None = None, threads: int | None = None) -> None: ...
    @property
    def config(self) -> dict[str, Any]:
        """Every hyper-parameter (``t_obs``, ``t_pred``, ``dt``, ``grid``, ``extent_m``, ...)."""
    @property
    def training(self) -> dict[str, Any]:
        """The ``training`` metadata of the weights file (dataset, fold, epochs, losses, ...)."""
    @property
    def parameter_counts(self) -> dict[str, int]:
        """Learned parameters per network: ``interaction`` (when present), ``prediction``."""
    @property
    def format_version(self) -> int:
        """The weights file's ``format_version``."""
    @property
    def weights(self) -> str:
        """The weights path, or ``<built-in visionnet-compact>``."""
    @property
    def threads(self) -> int:
        """Worker threads of the model's pool."""
    @overload
    def predict(
        self,
        history: FloatArray,
        widths: Widths = None,
        mirror: bool = False,
        turn_standing: float | None = None,
        modes: None = None,
    ) -> npt.NDArray[np.float64]: ...
    @overload
    def predict(
        self,
        history: FloatArray,
        widths: Widths = None,
        mirror: bool = False,
        turn_standing: float | None = None,
        *,
        modes: int,
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]: ...
    def predict(
        self,
        history: FloatArray,
        widths: Widths = None,
        mirror: bool = False,
        turn_standing: float | None = None,
        modes: int | None = None,
    ) -> npt.NDArray[np.float64] | tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Predicts the future positions of every agent of one scene.

        Args:
            history: World positions ``[N, T_obs, 2]`` (float64 or float32) in metres, the
                ``T_obs`` observed steps of each agent, oldest first, ``dt`` apart.
            widths: Agent widths in metres: ``None`` (``config["width"]``), one number for
                all, or an array ``[N]``.
            mirror: Average with the prediction for the mirrored scene, as
                :func:`evaluate` (``visionnet predict --mirror``).
            turn_standing: A speed in m/s: agents slower than it are also predicted with
                their frame turned by 90, 180 and 270 degrees, as :func:`evaluate`.
            modes: ``K`` futures per agent decoded from the predicted maps (``visionnet
                predict --modes``, docs/modes.md): mode 1 is the prediction without
                ``modes``, the others by probability. At least 1; above 1 not with
                ``mirror`` or ``turn_standing`` (``ValueError``).

        Returns:
            World positions ``[N, T, 2]``, float64; with ``modes``, ``(positions
            [N, K, T, 2], probabilities [N, K])``, each agent's probabilities summing to 1.
        """
    def forward(self, history: FloatArray, widths: Widths = None) -> dict[str, np.ndarray]:
        """Runs the networks on one scene and returns maps, inputs and frames.

        Args:
            history: World positions ``[N, T_obs, 2]``.
            widths: As for :meth:`predict`.

        Returns:
            ``ogm`` (sigmoid maps), ``logits``, ``gdas`` and ``mask`` (the last two absent
            without an interaction network), float32 ``[N, T, H, W]``; the inputs
            ``input_ogm`` ``[N, T_obs, H, W]``, ``features`` ``[P, T_obs, 6]``,
            ``basic_dis``, ``noise_dis`` ``[P, T_obs, H, W]`` (float32), ``pair_target``
            ``[P]``, ``self_pair`` ``[N]`` (int64); and the target frames ``origin``
            ``[N, 2]``, ``heading`` ``[N]`` (float64, radians).
        """
    def forward_inputs(
        self,
        ogm: FloatArray,
        features: FloatArray,
        basic_dis: FloatArray,
        noise_dis: FloatArray,
        pair_target: npt.NDArray[np.int64],
        self_pair: npt.NDArray[np.int64],
    ) -> dict[str, npt.NDArray[np.float32]]:
        """Runs the networks on given rasters (the entry point of parity tests).

        Args:
            ogm: Observed OGMs ``[N, T_obs, H, W]``.
            features: Motion-state features ``[P, T_obs, 6]``.
            basic_dis: B-DIS ``[P, T_obs, H, W]``.
            noise_dis: Normalised N-DIS ``[P, T_obs, H, W]``.
            pair_target: Target of each pair ``[P]``, non-decreasing, int64.
            self_pair: Pair row of each target itself ``[N]``, int64.

        Returns:
            ``ogm``, ``logits``, and ``gdas``, ``mask`` when the model has an interaction
            network; float32 ``[N, T, H, W]``.
        """
    def loss(
        self, history: FloatArray, future: FloatArray, widths: Widths = None
    ) -> dict[str, float]:
        """The losses of SPEC §6 on one scene.

        Args:
            history: World positions ``[N, T_obs, 2]``.
            future: True world positions ``[N, T, 2]``.
            widths: As for :meth:`predict`.

        Returns:
            ``l_r`` (Eq. 22), ``l_d`` (Eq. 23), ``l`` (Eq. 24), ``l_ce`` and ``total``
            ``= l + lambda_ce * l_ce``.
        """
    def evaluate(
        self,
        data_dir: PathLike | None = None,
        fold: str | None = None,
        split: str = "test",
        stride: int = 1,
        mirror: bool = False,
        turn_standing: float | None = None,
        modes: int = 1,
    ) -> dict[str, Any]:
        """ADE/FDE/MSE, min-ADE/min-FDE over ``modes``, NLL and collision rates of this
        model on ``data_dir/fold/split/``; see :func:`evaluate` (``data_dir`` defaults to the
        shipped ``data/eth_ucy``; ``fold`` is required)."""

ConfigLike = str | Model | Mapping[str, Any] | None

class Tracks:
    """The rows of one tracks file, sorted by (frame, agent). Read-only and dict-like:
    ``tracks["x"]`` equals ``tracks.x``; keys ``frame``, ``agent_id``, ``x``, ``y``, ``width``.
    """

    @property
    def name(self) -> str:
        """The file the rows came from."""
    @property
    def frame(self) -> npt.NDArray[np.int64]:
        """Frame id of every row ``[R]``."""
    @property
    def agent_id(self) -> npt.NDArray[np.int64] | npt.NDArray[np.str_]:
        """Agent id of every row ``[R]``: int64 when every id of the file is an integer
        (``1.0`` reads as 1), else str, each id exactly as the file gives it."""
    @property
    def resampling(self) -> str | None:
        """What resampling to the model's step did (``read_tracks(..., fps=)`` or a
        ``timestamp`` column), else ``None``."""
    @property
    def x(self) -> npt.NDArray[np.float64]:
        """x in metres ``[R]``."""
    @property
    def y(self) -> npt.NDArray[np.float64]:
        """y in metres ``[R]``."""
    @property
    def width(self) -> npt.NDArray[np.float64]:
        """Width in metres ``[R]``: the file's, else 0.5 (see :attr:`has_width`)."""
    @property
    def has_width(self) -> npt.NDArray[np.bool_]:
        """Whether the file gives each row's width ``[R]``."""
    @property
    def frames(self) -> npt.NDArray[np.int64]:
        """Unique frame ids, increasing."""
    @property
    def frame_step(self) -> int:
        """The most common step between consecutive unique frame ids (10 for ETH/UCY)."""
    def keys(self) -> list[str]: ...
    def to_dict(self) -> dict[str, np.ndarray]:
        """The columns as a dict of numpy arrays."""
    def __getitem__(self, key: str) -> np.ndarray: ...
    def __contains__(self, key: str) -> bool: ...
    def __len__(self) -> int: ...

def read_tracks(path: PathLike, fps: float | None = None, dt: float | None = None) -> Tracks:
    """Reads a tracks file, as ``visionnet predict`` does.

    Args:
        path: A CSV file with a header naming ``frame``, ``agent_id``, ``x``, ``y`` (and
            optionally ``width``, ``type``, ``timestamp`` in seconds), or an ETH/UCY file
            ``frame ped x y`` (whitespace-separated, no header). Agent ids are any token.
        fps: The frame rate the frame ids count (``predict --fps``). Given, or when the file
            has a ``timestamp`` column, every agent's track is resampled to the model's step
            ``dt``: every k-th frame where ``fps * dt`` is a whole number, linear interpolation
            between the two nearest rows otherwise (see :attr:`Tracks.resampling`); frame ids
            stay on the input's clock, rounded to whole frames. A file whose rows are further
            apart than ``dt`` is refused.
        dt: The step to resample to, seconds (default: the built-in model's, 0.4).

    Returns:
        The rows, sorted by (frame, agent).

    Raises:
        OSError: The file cannot be read.
        ValueError: A malformed row (the message names the file, line and column).
    """

def windows(
    tracks: Tracks | Mapping[str, np.ndarray],
    t_obs: int = 8,
    t_pred: int = 20,
    stride: int = 1,
    default_width: float = 0.5,
) -> list[dict[str, np.ndarray]]:
    """Cuts tracks into the windows of the Social-GAN protocol (SPEC §1).

    A window is ``t_pred`` consecutive unique frames; its agents are those present in all
    of them (increasing id); a window counts only with at least 2 agents.

    Args:
        tracks: What :func:`read_tracks` returns, or a dict of 1-d arrays ``frame``,
            ``agent_id`` (int64, or str: an array or a list), ``x``, ``y`` and optionally
            ``width`` (NaN: not given).
        t_obs: Observed steps (checked: ``0 < t_obs < t_pred``).
        t_pred: Frames per window.
        stride: Frames between window starts.
        default_width: Width for agents whose file gives none.

    Returns:
        One dict per window: ``frames`` int64 ``[t_pred]``, ``agent_ids`` ``[A]`` (int64 when
        every id is an integer, else str),
        ``positions`` float64 ``[A, t_pred, 2]``, ``widths`` float64 ``[A]``.
    """

def rasterize(
    history: FloatArray,
    future: FloatArray | None = None,
    widths: Widths = None,
    config: ConfigLike = None,
) -> dict[str, np.ndarray]:
    """Builds the per-target network inputs of one scene (SPEC §2-4), every agent a target.

    Args:
        history: World positions ``[N, T_obs, 2]``.
        future: True world positions ``[N, T, 2]``, for the ground truth.
        widths: As for :meth:`Model.predict`.
        config: ``None`` (the built-in model's config), a preset name (``"compact"``,
            ``"paper"``), a :class:`Model`, or a dict of config keys laid over the
            built-in config.

    Returns:
        ``ogm`` ``[N, T_obs, H, W]``, ``features`` ``[P, T_obs, 6]``, ``basic_dis``,
        ``noise_dis`` ``[P, T_obs, H, W]`` (float32), ``pair_target`` ``[P]``,
        ``self_pair`` ``[N]`` (int64), ``origin`` ``[N, 2]``, ``heading`` ``[N]``,
        ``advance`` ``[N, 2]`` (float64: the local step by which each future step's map moves
        on; zeros unless ``future_frame = "constant_velocity"``); with ``future``, also
        ``ogm_gt`` ``[N, T, H, W]`` (in the predicted maps' frame) and ``valid`` ``[N, T]``
        (float32), and, where the predicted maps are not in the target frame on the observed
        grid, ``ogm_gt_d`` ``[N, T, H, W]``: the same OGMs there, which ``L_d`` compares with
        the GDAS.
    """

def decode(
    logits: FloatArray,
    origin: FloatArray,
    heading: FloatArray,
    config: ConfigLike = None,
    advance: FloatArray | None = None,
) -> npt.NDArray[np.float64]:
    """Decodes logits into world positions (SPEC §7: argmax, then a soft-argmax window of
    ``decode_window`` cells, centred on the argmax cell or, with ``decode_centre = "mean"``,
    moved onto its own expectation; on the grid placed by ``future_anchor``).

    Args:
        logits: ``Decode_p`` logits ``[N, T, H, W]`` (before the sigmoid).
        origin: Target-frame origins ``[N, 2]`` (world metres).
        heading: Target-frame headings ``[N]`` (radians).
        config: As for :func:`rasterize`.
        advance: ``[N, 2]``, the ``advance`` of :func:`rasterize` or :meth:`Model.forward`:
            step ``s``'s map (0-based) has its origin at ``(s + 1) * advance`` in the target
            frame. Required where ``future_frame = "constant_velocity"``; zero or ``None``
            otherwise.

    Returns:
        World positions ``[N, T, 2]``, float64.
    """

def evaluate(
    data_dir: PathLike | None = None,
    fold: str | None = None,
    model: Literal["visionnet", "cv", "linear"] = "visionnet",
    weights: PathLike | None = None,
    split: str = "test",
    stride: int = 1,
    threads: int | None = None,
    mirror: bool = False,
    turn_standing: float | None = None,
    modes: int = 1,
) -> dict[str, Any]:
    """Metrics of a predictor on ``data_dir/fold/split/`` (as ``visionnet eval --json``).

    Args:
        data_dir: Folder with one folder per fold, each holding ``train``/``val``/``test``
            (default: ``$VISIONNET_DATA``, else the ETH/UCY folds shipped in the project's
            ``data/eth_ucy``).
        fold: Fold name, e.g. ``"zara1"`` (required).
        model: ``"visionnet"`` (the network), ``"cv"`` (constant velocity) or ``"linear"``.
        weights: Weights file for ``"visionnet"`` (default: the built-in weights).
        split: ``"test"``, ``"val"`` or ``"train"``.
        stride: Frames between window starts (the protocol: 1).
        threads: Worker threads (default: ``RAYON_NUM_THREADS``, else every CPU).
        mirror: Average each prediction with the prediction for the mirrored scene
            (``y -> -y``), mirrored back: a test-time ensemble of the same weights at twice
            the work (``visionnet eval --mirror``).
        turn_standing: A speed in m/s: targets whose last observed speed is below it
            (standing still, their frame's heading is jitter) are also predicted with their
            frame turned by 90, 180 and 270 degrees and the predictions averaged
            (``visionnet eval --turn-standing``).
        modes: Modes per target for ``min_ade`` / ``min_fde`` (``visionnet eval --modes``;
            20 for the best-of-20 protocol; the baselines have one). Above 1 not with
            ``mirror`` or ``turn_standing``.

    Returns:
        ``{"predictor", "fold", "split", "files": [...], "overall": {...}}``, each file and
        ``overall`` with ``file``, ``windows``, ``targets``, ``ade``, ``fde``, ``mse``
        (``None`` for the baselines), ``modes``, ``min_ade``, ``min_fde``, ``nll`` and
        ``nll_outside`` (the mean negative log-likelihood of the true positions under the
        maps, density per square metre, and the fraction outside the grid; ``None`` without
        maps or with the views), ``col_pred`` and ``col_gt`` (TrajNet++'s Col-I and Col-II
        of the single prediction, fractions of targets); docs/modes.md.
    """

def ade_fde(pred: FloatArray, gt: FloatArray) -> tuple[float, float]:
    """ADE and FDE (metres) of predicted against true positions, both ``[N, T, 2]``."""

def keep_apart(
    positions: FloatArray,
    clearance: float,
    held: Sequence[bool] | npt.NDArray[np.bool_] | None = None,
) -> npt.NDArray[np.float64]:
    """The predictions of one scene, ``[N, T, 2]``, pushed apart until every two are at least
    ``clearance`` metres apart at each step and half-way between steps: the engine's rule for a
    weights file's ``clearance`` (``visionnet predict --clearance``). ``held``, one boolean per
    target, names those that hold their place (a file's ``clearance_holds_standing``: the
    targets standing still under its ``standing_speed``); a moving target makes all the room
    it needs from them, and two held targets share it. A new array.

    Raises:
        ValueError: ``positions`` is not ``[N, T, 2]``, ``clearance`` is not a positive
            distance, or ``held`` does not have ``N`` values.
    """

def collisions(
    pred: FloatArray, gt: FloatArray
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
    """TrajNet++'s Col-I and Col-II of one window, both arrays ``[N, T, 2]`` of every agent in
    the same order: whether each agent's prediction comes within 0.2 m of another agent's
    prediction, and of another agent's true path (``visionnet eval``'s ``col_pred``,
    ``col_gt``)."""
