"""NetVLAD global descriptors (VGG16 conv5_3 + NetVLAD, optional PCA-whitening) from a checkpoint.

The paper retrieves reference images with NetVLAD (Arandjelović et al., CVPR 2016). No package
in this environment ships NetVLAD weights and nothing is ever downloaded, so the weights come
from a checkpoint file the user points the configuration at; without one the pipeline keeps
using the weight-free VLAD of :mod:`calyxcheck.retrieval`. The descriptors produced here are
drop-in replacements for :meth:`calyxcheck.retrieval.Vocabulary.vlad`: (D,) float32, L2 = 1,
compared by cosine similarity with :func:`calyxcheck.retrieval.top_k`.

Architecture (pure torch; torchvision is not needed):

* ``encoder``: torchvision's ``vgg16().features`` without its last ReLU and max-pool
  (``list(features.children())[:-2]``, as in ``Nanne/pytorch-NetVlad`` and Patch-NetVLAD): the
  13 3x3 convolutions with their ReLUs and four 2x2 max-pools, ending on conv5_3 itself. Module
  indices are torchvision's ``features.N`` (convolutions at 0, 2, 5, 7, 10, 12, 14, 17, 19, 21,
  24, 26, 28), so checkpoint keys ``encoder.N.weight`` load unchanged. Output: (B, 512, h/16,
  w/16) for an (B, 3, h, w) input (floor division at each pool).
* ``pool``: the NetVLAD layer of ``Nanne/pytorch-NetVlad`` with K clusters (64 in the paper):
  local descriptors L2-normalised over channels, soft-assignment ``softmax_k(conv1x1(x))``,
  assignment-weighted residuals to the centroids summed over pixels, intra-normalised per
  cluster, flattened cluster-major to (B, K*512) and L2-normalised.
* ``whiten`` (optional): PCA-whitening ``Linear(K*512, P)`` (P = 4096 in the paper) followed by
  L2-normalisation.

Supported checkpoints (read with ``torch.load(..., weights_only=True)``, never unsafe pickle):

(a) the ``Nanne/pytorch-NetVlad`` / Patch-NetVLAD training format: a dict whose ``state_dict``
    holds ``encoder.N.weight`` / ``encoder.N.bias``, ``pool.conv.weight`` (``pool.conv.bias``
    for ``--vladv2``) and ``pool.centroids``. Its other entries (epoch, recalls as numpy
    scalars, an ``argparse.Namespace`` of options, the optimizer state) are ignored; numpy
    scalars/dtypes and ``argparse.Namespace`` are the only non-tensor classes allowed when
    unpickling.
(b) a plain state dict with the same keys.

In both, whitening is ``whiten.weight`` (P, K*512) and ``whiten.bias`` (P,), or Patch-NetVLAD's
``WPCA.0.weight`` (P, K*512, 1, 1) and ``WPCA.0.bias`` (e.g. its ``*_WPCA4096.pth.tar``);
``module.`` segments left by ``nn.DataParallel`` are dropped. K, the presence of the
soft-assignment bias and the whitening (and P) are inferred from the keys.

Input preprocessing is that of pytorch-NetVlad / Patch-NetVLAD (torchvision ImageNet
normalisation of RGB in [0, 1]): the grey image is replicated to three channels. Checkpoints
converted from the original MatConvNet release (as hloc does at run time) expect 0-255 input
minus the mean colour and a dimension-major VLAD layout; they are not supported as such.
"""

from __future__ import annotations

import argparse
import logging
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .learned import per_image_masks, select_device, torch_threads

log = logging.getLogger(__name__)

__all__ = [
    "ENCODER_DIM",
    "ENCODER_STRIDE",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "NetVLAD",
    "NetVLADDescriptor",
    "NetVLADLayer",
    "NetVLADUnavailable",
    "build_vgg16_encoder",
    "clear_model_cache",
    "load_netvlad",
    "save_random_checkpoint",
]

#: channels of VGG16 conv5_3, the dimension of NetVLAD's local descriptors
ENCODER_DIM = 512
#: torchvision's ImageNet normalisation of RGB in [0, 1], used by pytorch-NetVlad
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
#: total stride of the encoder (four 2x2 max-pools): images need at least this many pixels a side
ENCODER_STRIDE = 16

#: torchvision's VGG16 configuration "D": output channels of each 3x3 conv, "M" a 2x2 max-pool
_VGG16_CFG: tuple[int | str, ...] = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M",
                                     512, 512, 512, "M", 512, 512, 512, "M")

#: non-tensor classes found in real NetVLAD training checkpoints that are safe to rebuild while
#: unpickling: numpy scalars (recalls, best score) with their dtypes, and argparse options. Each
#: entry is (object, "module.name" as written in the pickle); numpy 1.x wrote ``numpy.core``.
_NP_SCALAR = np._core.multiarray.scalar          # numpy >= 2 (pinned in pyproject.toml)
_SAFE_GLOBALS: list[tuple[object, str]] = [
    (_NP_SCALAR, "numpy._core.multiarray.scalar"),
    (_NP_SCALAR, "numpy.core.multiarray.scalar"),
    (np.dtype, "numpy.dtype"),
    (argparse.Namespace, "argparse.Namespace"),
] + [(type(np.dtype(t)), f"numpy.dtypes.{type(np.dtype(t)).__name__}")
     for t in ("f8", "f4", "f2", "i8", "i4", "i2", "i1", "u8", "u4", "u2", "u1", "?")]

#: key written by :func:`save_random_checkpoint`, so that loading such a file can warn
_RANDOM_MARK = "calyxcheck_random_weights"


class NetVLADUnavailable(RuntimeError):
    """A NetVLAD checkpoint (or the device asked for) cannot be used; the message names the
    file and the problem."""


# ------------------------------------------------------------------------------ model
def build_vgg16_encoder() -> nn.Sequential:
    """VGG16 ``features`` cropped at conv5_3: torchvision's ``vgg16().features[:-2]``.

    Returns
    -------
    nn.Sequential
        29 modules numbered like torchvision's ``features.N`` (3x3 convs with padding 1 at 0, 2,
        5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28, each but the last followed by a ReLU; 2x2
        max-pools at 4, 9, 16, 23). Maps (B, 3, h, w) to (B, 512, h', w'), h' = h // 16 for
        h divisible by 16 (floor at each pool otherwise). Weights are torch's default
        initialisation; load real ones from a checkpoint.
    """
    layers: list[nn.Module] = []
    in_ch = 3
    for v in _VGG16_CFG:
        if v == "M":
            layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
        else:
            layers += [nn.Conv2d(in_ch, int(v), kernel_size=3, padding=1), nn.ReLU(inplace=True)]
            in_ch = int(v)
    return nn.Sequential(*layers[:-2])          # drop the final ReLU and max-pool


class NetVLADLayer(nn.Module):
    """The NetVLAD pooling layer of ``Nanne/pytorch-NetVlad`` (vectorised, same result).

    Parameters
    ----------
    num_clusters : int
        K, the number of clusters (visual words).
    dim : int
        C, the dimension of the local descriptors (512 for VGG16 conv5_3).
    conv_bias : bool
        Whether the 1x1 soft-assignment convolution has a bias (pytorch-NetVlad's ``vladv2``).
    normalize_input : bool
        L2-normalise each local descriptor over its C channels first (pytorch-NetVlad's default,
        used by all its checkpoints).

    Attributes
    ----------
    conv : nn.Conv2d
        C -> K 1x1 convolution whose softmax over K is the soft-assignment.
    centroids : nn.Parameter
        (K, C) cluster centres.
    """

    def __init__(self, num_clusters: int = 64, dim: int = ENCODER_DIM, conv_bias: bool = False,
                 normalize_input: bool = True):
        super().__init__()
        if num_clusters < 1 or dim < 1:
            raise ValueError(f"num_clusters and dim must be >= 1, not {num_clusters}, {dim}")
        self.num_clusters = int(num_clusters)
        self.dim = int(dim)
        self.normalize_input = bool(normalize_input)
        self.conv = nn.Conv2d(dim, num_clusters, kernel_size=(1, 1), bias=conv_bias)
        self.centroids = nn.Parameter(torch.rand(num_clusters, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, h, w) feature map -> (B, K*C) VLAD, cluster-major, L2 = 1 per row."""
        n, c = x.shape[:2]
        if c != self.dim:
            raise ValueError(f"NetVLAD layer expects {self.dim} channels, got {c}")
        if self.normalize_input:
            x = F.normalize(x, p=2, dim=1)                                  # per local descriptor
        assign = F.softmax(self.conv(x).view(n, self.num_clusters, -1), dim=1)   # (B, K, N)
        xf = x.reshape(n, c, -1)                                                 # (B, C, N)
        # sum_i a_ki (x_i - c_k) = (A X^T)_k - (sum_i a_ki) c_k
        vlad = torch.bmm(assign, xf.transpose(1, 2)) \
            - assign.sum(dim=2, keepdim=True) * self.centroids[None]             # (B, K, C)
        vlad = F.normalize(vlad, p=2, dim=2)                           # intra-normalisation
        return F.normalize(vlad.reshape(n, -1), p=2, dim=1)


class NetVLAD(nn.Module):
    """VGG16 conv5_3 encoder + NetVLAD layer (+ optional PCA-whitening), as in the paper.

    Parameters
    ----------
    num_clusters : int
        K (64 in the paper and in pytorch-NetVlad).
    conv_bias : bool
        Whether the soft-assignment convolution has a bias (pytorch-NetVlad ``--vladv2``).
    whiten_dim : int or None
        P, the output dimension of the PCA-whitening ``Linear(K*512, P)``; None: no whitening.
    whiten_bias : bool
        Whether the whitening has a bias (the mean projection; True in all known checkpoints).

    Attributes
    ----------
    encoder : nn.Sequential
        :func:`build_vgg16_encoder`, indices as torchvision's ``features.N``.
    pool : NetVLADLayer
        K clusters over 512-D conv5_3 descriptors.
    whiten : nn.Linear or None
        (K*512) -> P, followed by L2-normalisation.
    output_dim : int
        D of the descriptors: P with whitening, K*512 without.
    """

    def __init__(self, num_clusters: int = 64, conv_bias: bool = False,
                 whiten_dim: int | None = None, whiten_bias: bool = True):
        super().__init__()
        self.encoder = build_vgg16_encoder()
        self.pool = NetVLADLayer(num_clusters, ENCODER_DIM, conv_bias=conv_bias)
        self.whiten = (nn.Linear(num_clusters * ENCODER_DIM, int(whiten_dim), bias=whiten_bias)
                       if whiten_dim else None)

    @property
    def num_clusters(self) -> int:
        return self.pool.num_clusters

    @property
    def output_dim(self) -> int:
        return self.whiten.out_features if self.whiten is not None \
            else self.pool.num_clusters * self.pool.dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, h, w) normalised images (h, w >= 16) -> (B, D) descriptors, L2 = 1 per row."""
        v = self.pool(self.encoder(x))
        if self.whiten is not None:
            v = F.normalize(self.whiten(v), p=2, dim=1)
        return v


# ------------------------------------------------------------------------------ checkpoints
def _read_checkpoint(path: Path) -> object:
    """``torch.load`` restricted to tensors, plain containers and :data:`_SAFE_GLOBALS`."""
    if not path.exists():
        raise NetVLADUnavailable(f"NetVLAD checkpoint {path}: no such file")
    if not path.is_file():
        raise NetVLADUnavailable(f"NetVLAD checkpoint {path}: not a regular file")
    try:
        with torch.serialization.safe_globals(_SAFE_GLOBALS):
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:      # torch raises many kinds on foreign or truncated files
        text = str(exc)
        unsafe: list[str] = []
        try:
            unsafe = list(torch.serialization.get_unsafe_globals_in_checkpoint(path))
        except (ValueError, RuntimeError, OSError, KeyError):   # not a zip checkpoint
            unsafe = re.findall(r"Unsupported global: GLOBAL ([\w.]+)", text)
        allowed = {name for _, name in _SAFE_GLOBALS}
        unsafe = [g for g in unsafe if g not in allowed]
        if unsafe:
            raise NetVLADUnavailable(
                f"NetVLAD checkpoint {path}: refusing to unpickle arbitrary objects "
                f"({', '.join(sorted(set(unsafe))[:5])}); only tensors and plain containers are "
                "loaded. In an environment you trust, re-save just its weights with "
                "torch.save(torch.load(path, weights_only=False)['state_dict'], new_path)") from exc
        m = re.search(r"WeightsUnpickler error:\s*(\S[^\n]*)", text)
        first = m.group(1) if m else next((ln.strip() for ln in text.splitlines() if ln.strip()),
                                          "no message")
        raise NetVLADUnavailable(f"NetVLAD checkpoint {path}: not a readable torch checkpoint "
                                 f"({type(exc).__name__}: {first[:300]})") from exc


def _normalise_keys(state: Mapping[str, object]) -> dict[str, object]:
    """Drop ``nn.DataParallel``'s ``module.`` segments and map Patch-NetVLAD's ``WPCA.0.*``
    (a 1x1 Conv2d) to ``whiten.*`` (a Linear)."""
    out: dict[str, object] = {}
    for key, val in state.items():
        k = ".".join(p for p in str(key).split(".") if p != "module")
        if k.startswith("WPCA.0."):
            k = "whiten." + k[len("WPCA.0."):]
            if k == "whiten.weight" and isinstance(val, torch.Tensor) and val.ndim == 4 \
                    and val.shape[2:] == (1, 1):
                val = val.reshape(val.shape[0], val.shape[1])
        out[k] = val
    return out


def _state_dict_of(obj: object, path: Path) -> dict[str, object]:
    """The model state dict inside a loaded checkpoint (format (a) or (b))."""
    if isinstance(obj, Mapping) and isinstance(obj.get("state_dict"), Mapping):
        obj = obj["state_dict"]
    if not isinstance(obj, Mapping) or not any(isinstance(v, torch.Tensor) for v in obj.values()):
        what = f"a dict with keys {sorted(map(str, obj))[:6]}" if isinstance(obj, Mapping) \
            else type(obj).__name__
        raise NetVLADUnavailable(f"NetVLAD checkpoint {path}: holds {what}, neither a state dict "
                                 "nor a dict with a 'state_dict' entry")
    return _normalise_keys(obj)


def _shape(t: object) -> tuple[int, ...] | None:
    return tuple(t.shape) if isinstance(t, torch.Tensor) else None


def load_netvlad(path: str | os.PathLike, device: str = "auto") -> NetVLAD:
    """Build a :class:`NetVLAD` from a checkpoint file, in eval mode on ``device``.

    Parameters
    ----------
    path : str or path-like
        Checkpoint in format (a) ``{"state_dict": {...}, ...}`` or (b) a plain state dict, with
        keys ``encoder.N.weight/bias``, ``pool.conv.weight`` (``pool.conv.bias``),
        ``pool.centroids`` and optionally ``whiten.weight/bias`` or ``WPCA.0.weight/bias``
        (see the module docstring).
    device : str
        ``"auto"`` (CUDA when ``torch.cuda.is_available()``, else CPU), ``"cpu"``, ``"cuda"``,
        ``"cuda:N"``.

    Returns
    -------
    NetVLAD
        K = ``pool.centroids.shape[0]``, soft-assignment bias iff ``pool.conv.bias`` is present,
        whitening iff ``whiten.weight`` is present (P = its first dimension). Float32.

    Raises
    ------
    NetVLADUnavailable
        The file is missing, is not a torch checkpoint, would need unsafe unpickling, lacks a key
        (the message names the first), has a key the model does not know, or a tensor of the
        wrong shape; or ``device`` names a CUDA device that is not available. Every message
        names the file.
    """
    path = Path(path)
    dev = select_device(device, NetVLADUnavailable)
    raw = _read_checkpoint(path)
    state = _state_dict_of(raw, path)

    cent = _shape(state.get("pool.centroids"))
    conv = _shape(state.get("pool.conv.weight"))
    k = cent[0] if cent else conv[0] if conv else 64
    wshape = _shape(state.get("whiten.weight"))
    if "whiten.bias" in state and wshape is None:
        raise NetVLADUnavailable(f"NetVLAD checkpoint {path}: has 'whiten.bias' but no "
                                 "'whiten.weight'")
    with torch.device("meta"):       # shapes only: the checkpoint's tensors are assigned below
        model = NetVLAD(num_clusters=k, conv_bias="pool.conv.bias" in state,
                        whiten_dim=wshape[0] if wshape else None,
                        whiten_bias="whiten.bias" in state)
    expected = model.state_dict()
    missing = [key for key in expected if key not in state]
    if missing:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise NetVLADUnavailable(f"NetVLAD checkpoint {path}: missing key {missing[0]!r}{more} "
                                 f"(found {len(state)} keys, e.g. {sorted(state)[:3]})")
    unexpected = sorted(key for key in state if key not in expected)
    if unexpected:
        more = f" and {len(unexpected) - 1} more" if len(unexpected) > 1 else ""
        raise NetVLADUnavailable(f"NetVLAD checkpoint {path}: unexpected key {unexpected[0]!r}"
                                 f"{more} (not a VGG16 + NetVLAD checkpoint?)")
    tensors: dict[str, torch.Tensor] = {}
    for key, ref in expected.items():
        val = state[key]
        if not isinstance(val, torch.Tensor) or not val.is_floating_point():
            raise NetVLADUnavailable(f"NetVLAD checkpoint {path}: {key!r} is not a float tensor "
                                     f"({type(val).__name__})")
        if tuple(val.shape) != tuple(ref.shape):
            raise NetVLADUnavailable(f"NetVLAD checkpoint {path}: {key!r} has shape "
                                     f"{tuple(val.shape)}, expected {tuple(ref.shape)}")
        if not torch.isfinite(val).all():
            raise NetVLADUnavailable(f"NetVLAD checkpoint {path}: {key!r} has non-finite values")
        tensors[key] = val.detach().to(torch.float32).contiguous()
    model.load_state_dict(tensors, strict=True, assign=True)
    model = model.eval().requires_grad_(False).to(dev)
    if isinstance(raw, Mapping) and raw.get(_RANDOM_MARK):
        log.warning("NetVLAD checkpoint %s holds random weights (save_random_checkpoint): fine for "
                    "tests, meaningless for retrieval", path)
    log.info("NetVLAD loaded from %s: K=%d, soft-assignment bias %s, whitening %s, D=%d, on %s",
             path, model.num_clusters, model.pool.conv.bias is not None,
             f"to {model.whiten.out_features}" if model.whiten is not None else "none",
             model.output_dim, dev)
    return model


def save_random_checkpoint(path: str | os.PathLike, k: int = 64, whiten: bool = False,
                           seed: int = 0, whiten_dim: int = 4096) -> Path:
    """Write a NetVLAD checkpoint with random (seeded) weights in format (a).

    For tests and for checking that a pipeline set-up finds, loads and runs a checkpoint; the
    descriptors carry **no** retrieval quality (the encoder is not trained).
    :func:`load_netvlad` logs a warning when it loads such a file.

    Parameters
    ----------
    path : str or path-like
        Destination (parent folders are created). Written through a temporary name and renamed.
    k : int
        K, the number of clusters.
    whiten : bool
        Add a random ``whiten`` Linear(K*512, ``whiten_dim``) with bias. With K = 64 and 4096
        dimensions that matrix alone is 134 M parameters (537 MB on disk).
    seed : int
        Seed of the weights; the global torch RNG is left untouched.
    whiten_dim : int
        P, the whitened dimension.

    Returns
    -------
    Path
        ``path``. The file holds ``{"state_dict": ..., "epoch": 0, "calyxcheck_random_weights":
        True}``; the encoder uses torchvision's VGG initialisation (Kaiming normal, fan-out,
        zero bias), the centroids are random unit vectors and the soft-assignment weights are
        the centroids scaled by 10 (pytorch-NetVlad's initialisation form).
    """
    path = Path(path)
    gen = torch.Generator().manual_seed(int(seed))
    with torch.device("meta"):
        model = NetVLAD(num_clusters=k, whiten_dim=whiten_dim if whiten else None)
    state: dict[str, torch.Tensor] = {}
    for name, ref in model.state_dict().items():
        shape = tuple(ref.shape)
        if name.startswith("encoder.") and name.endswith(".weight"):
            fan_out = shape[0] * shape[2] * shape[3]
            t = torch.randn(shape, generator=gen) * (2.0 / fan_out) ** 0.5
        elif name.endswith(".bias"):
            t = torch.zeros(shape)
        elif name == "pool.centroids":
            t = F.normalize(torch.randn(shape, generator=gen), dim=1)
        elif name == "pool.conv.weight":
            continue                                  # from the centroids, below
        elif name == "whiten.weight":
            t = torch.randn(shape, generator=gen) / shape[1] ** 0.5
        else:                                         # pragma: no cover - all keys handled
            raise AssertionError(name)
        state[name] = t
    state["pool.conv.weight"] = (10.0 * state["pool.centroids"])[:, :, None, None].clone()
    state = {key: state[key] for key in model.state_dict()}          # the model's key order
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        torch.save({"state_dict": state, "epoch": 0, _RANDOM_MARK: True}, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    log.debug("random NetVLAD checkpoint written to %s (K=%d, whiten=%s, seed=%d)",
              path, k, whiten, seed)
    return path


# ------------------------------------------------------------------------------ descriptor
_MODELS: dict[tuple, NetVLAD] = {}       # (resolved path, size, mtime_ns, device) -> model


def _cached_model(path: Path, device: torch.device) -> NetVLAD:
    """:func:`load_netvlad`, cached per file version and device for the process."""
    try:
        st = path.stat()
        key: tuple | None = (str(path.resolve()), st.st_size, st.st_mtime_ns, str(device))
    except OSError:
        key = None                          # load_netvlad raises the proper error
    if key is None or key not in _MODELS:
        model = load_netvlad(path, str(device))
        if key is None:
            return model
        _MODELS[key] = model
    return _MODELS[key]


def clear_model_cache() -> None:
    """Forget the models cached by :class:`NetVLADDescriptor` (frees their memory)."""
    _MODELS.clear()


class NetVLADDescriptor:
    """Global NetVLAD descriptors of grey images, numpy in and out.

    Parameters
    ----------
    path : str or path-like
        Checkpoint, see :func:`load_netvlad`. The model is loaded once per process, file
        version and device (:func:`clear_model_cache` frees it).
    device : str
        ``"auto"``, ``"cpu"``, ``"cuda"``, ``"cuda:N"``.
    resize_px : int or None
        Resize each image (after masking) so that its longer side is this many pixels, keeping
        the aspect ratio (bilinear with antialiasing); None: native resolution. Both sides must
        end up >= 16 px.
    batch_size : int
        Images of the same size per forward pass in :meth:`describe_batch`.
    num_threads : int
        torch CPU threads during a call, restored afterwards (0: leave torch's setting).

    Attributes
    ----------
    model : NetVLAD
    dim : int
        D of the descriptors (K*512, or P with whitening).
    """

    def __init__(self, path: str | os.PathLike, device: str = "auto", resize_px: int | None = None,
                 batch_size: int = 8, num_threads: int = 1):
        if resize_px is not None and int(resize_px) < ENCODER_STRIDE:
            raise ValueError(f"resize_px must be >= {ENCODER_STRIDE} or None, not {resize_px}")
        if int(batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, not {batch_size}")
        if int(num_threads) < 0:
            raise ValueError(f"num_threads must be >= 0, not {num_threads}")
        self.path = Path(path)
        self.device = select_device(device, NetVLADUnavailable)
        self.resize_px = None if resize_px is None else int(resize_px)
        self.batch_size = int(batch_size)
        self.num_threads = int(num_threads)
        with torch_threads(self.num_threads):
            self.model = _cached_model(self.path, self.device)
        self.dim = self.model.output_dim
        self._mean = torch.tensor(IMAGENET_MEAN, device=self.device).view(3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD, device=self.device).view(3, 1, 1)

    def __call__(self, grey: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """Descriptor of one image.

        Parameters
        ----------
        grey : np.ndarray
            (h, w) uint8 grey image.
        mask : np.ndarray or None
            (h, w), non-zero where the image is valid (the field stop); pixels outside are set
            to the ImageNet mean colour (0 after normalisation) and so do not affect the result.

        Returns
        -------
        np.ndarray
            (D,) float32, L2 norm 1.
        """
        return self.describe_batch([grey], None if mask is None else [mask])[0]

    def describe_batch(self, greys: Sequence[np.ndarray],
                       mask: np.ndarray | Sequence[np.ndarray | None] | None = None) -> np.ndarray:
        """Descriptors of several images, ``batch_size`` same-sized images per forward pass.

        Parameters
        ----------
        greys : sequence of np.ndarray
            n (h, w) uint8 grey images (sizes may differ).
        mask : None, np.ndarray or sequence
            None; one (h, w) mask for every image; or one mask (or None) per image.

        Returns
        -------
        np.ndarray
            (n, D) float32, each row L2 norm 1 and equal, up to float rounding, to what
            :meth:`__call__` gives for that image.
        """
        n = len(greys)
        masks = per_image_masks(mask, n)
        for g, m in zip(greys, masks, strict=True):
            if not isinstance(g, np.ndarray) or g.ndim != 2 or g.dtype != np.uint8:
                raise ValueError(f"expected an (h, w) uint8 grey image, got "
                                 f"{getattr(g, 'shape', type(g))} {getattr(g, 'dtype', '')}")
            if m is not None and m.shape != g.shape:
                raise ValueError(f"mask {m.shape} and image {g.shape} differ in size")
            if min(self._size(g.shape)) < ENCODER_STRIDE:
                raise ValueError(f"image {g.shape} is too small for NetVLAD: both sides must be "
                                 f">= {ENCODER_STRIDE} px (after resize_px={self.resize_px})")
        out = np.zeros((n, self.dim), np.float32)
        by_shape: dict[tuple[int, ...], list[int]] = {}
        for i, g in enumerate(greys):
            by_shape.setdefault(g.shape, []).append(i)
        with torch_threads(self.num_threads), torch.inference_mode():
            for idx in by_shape.values():
                for s in range(0, len(idx), self.batch_size):
                    chunk = idx[s:s + self.batch_size]
                    x = torch.cat([self._preprocess(greys[i], masks[i]) for i in chunk])
                    out[chunk] = self.model(x).float().cpu().numpy()
        return out

    def _size(self, shape: tuple[int, ...]) -> tuple[int, int]:
        """(h, w) fed to the network for an image of ``shape``."""
        h, w = int(shape[0]), int(shape[1])
        if self.resize_px is None:
            return h, w
        s = self.resize_px / max(h, w)
        return max(1, round(h * s)), max(1, round(w * s))

    def _preprocess(self, grey: np.ndarray, mask: np.ndarray | None) -> torch.Tensor:
        """(h, w) uint8 -> (1, 3, h', w') float32: grey to RGB in [0, 1], ImageNet-normalised,
        0 (the mean colour) outside the mask, resized to ``resize_px``."""
        g = torch.from_numpy(np.ascontiguousarray(grey)).to(self.device, torch.float32).div_(255.0)
        x = (g[None] - self._mean) / self._std                           # (3, h, w)
        if mask is not None:
            x = x * torch.from_numpy(np.ascontiguousarray(mask) != 0).to(self.device)[None]
        size = self._size(grey.shape)
        if size != tuple(grey.shape):
            x = F.interpolate(x[None], size=size, mode="bilinear", align_corners=False,
                              antialias=True)[0]
        return x[None]
