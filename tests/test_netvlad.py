"""NetVLAD (calyxcheck.netvlad): checkpoint formats and their errors, torchvision's layer
numbering, the NetVLAD layer against an independent numpy implementation, preprocessing,
batching and the mask. Random seeded checkpoints only: nothing is downloaded."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
import torch

from calyxcheck import netvlad as nv

K = 8                  # clusters in the test checkpoints (the paper's 64 only makes bigger files)
TORCHVISION_CONV_IDX = ["0", "2", "5", "7", "10", "12", "14", "17", "19", "21", "24", "26", "28"]


class _NotAllowed:
    """A class that a weights-only load must refuse to rebuild."""


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return nv.save_random_checkpoint(tmp_path_factory.mktemp("nv") / "random.pth.tar", k=K, seed=3)


@pytest.fixture(scope="module")
def ckpt_white(tmp_path_factory):
    return nv.save_random_checkpoint(tmp_path_factory.mktemp("nvw") / "random_wpca.pth.tar", k=K,
                                     whiten=True, seed=4)


@pytest.fixture(scope="module")
def greys():
    rng = np.random.default_rng(0)
    base = rng.integers(0, 256, (64, 64), dtype=np.uint8)
    return [base, np.ascontiguousarray(base[::-1]),
            rng.integers(0, 256, (96, 80), dtype=np.uint8), np.ascontiguousarray(base.T)]


def _probe(model: nv.NetVLAD) -> torch.Tensor:
    with torch.inference_mode():
        return model(torch.randn(2, 3, 48, 64, generator=torch.Generator().manual_seed(1)))


# ------------------------------------------------------------------------------ loading, output
@pytest.mark.parametrize("white", [False, True])
def test_descriptor_shape_norm_and_batching(ckpt, ckpt_white, greys, white):
    desc = nv.NetVLADDescriptor(ckpt_white if white else ckpt, device="cpu", batch_size=2)
    dim = 4096 if white else K * nv.ENCODER_DIM
    assert desc.dim == dim
    single = np.stack([desc(g) for g in greys])
    assert single.shape == (len(greys), dim) and single.dtype == np.float32
    assert np.isfinite(single).all()
    np.testing.assert_allclose(np.linalg.norm(single, axis=1), 1.0, atol=1e-5)
    batch = desc.describe_batch(greys)          # two sizes, batches of 2 and 1
    assert batch.shape == single.shape and batch.dtype == np.float32
    np.testing.assert_allclose(batch, single, atol=1e-5)
    assert not np.allclose(single[0], single[1], atol=1e-5)     # the input matters


def test_plain_state_dict_and_foreign_layouts(ckpt, ckpt_white, tmp_path):
    for i, src in enumerate((ckpt, ckpt_white)):
        model = nv.load_netvlad(src, device="cpu")
        ref = _probe(model)
        plain = tmp_path / f"plain{i}.pth"
        torch.save(model.state_dict(), plain)                          # format (b)
        again = nv.load_netvlad(plain, device="cpu")
        assert again.num_clusters == K and (again.whiten is not None) == (i == 1)
        torch.testing.assert_close(_probe(again), ref, atol=1e-6, rtol=0)

        # pytorch-NetVlad's training checkpoint: numpy-scalar recalls, DataParallel prefixes,
        # argparse options, optimizer state; Patch-NetVLAD's WPCA as a 1x1 conv
        state = {}
        for key, val in model.state_dict().items():
            if key.startswith("encoder."):
                key = key.replace("encoder.", "encoder.module.", 1)
            elif key.startswith("whiten."):
                key = key.replace("whiten.", "WPCA.0.", 1)
                val = val[:, :, None, None].double() if val.ndim == 2 else val.double()
            state[key] = val
        training = tmp_path / f"training{i}.pth.tar"
        torch.save({"epoch": 5, "state_dict": state,
                    "recalls": {1: np.float64(0.8), 5: np.float64(0.9)},
                    "best_score": np.float64(0.9),
                    "optimizer": {"state": {}, "param_groups": [{"lr": 1e-4}]},
                    "parse_opts": argparse.Namespace(arch="vgg16", num_clusters=K)}, training)
        torch.testing.assert_close(_probe(nv.load_netvlad(training, device="cpu")), ref,
                                   atol=1e-6, rtol=0)
        plain.unlink()                 # up to 190 MB each: keep the test's footprint small
        training.unlink()


def test_conv_bias_inferred_from_keys(ckpt, tmp_path):
    state = nv.load_netvlad(ckpt, device="cpu").state_dict()
    assert "pool.conv.bias" not in state
    state["pool.conv.bias"] = torch.linspace(-1, 1, K)
    torch.save({"state_dict": state}, tmp_path / "v2.pth")
    model = nv.load_netvlad(tmp_path / "v2.pth", device="cpu")
    torch.testing.assert_close(model.pool.conv.bias, state["pool.conv.bias"])


def test_random_checkpoint_is_seeded(tmp_path, ckpt):
    state = torch.get_rng_state()
    again = nv.save_random_checkpoint(tmp_path / "again.pth", k=K, seed=3)
    assert torch.equal(torch.get_rng_state(), state)          # the global RNG is untouched
    a = torch.load(ckpt, weights_only=True)["state_dict"]
    b = torch.load(again, weights_only=True)["state_dict"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    again.unlink()


# ------------------------------------------------------------------------------ architecture
def test_encoder_uses_torchvision_numbering(ckpt):
    model = nv.load_netvlad(ckpt, device="cpu")
    mods = list(model.encoder.named_children())
    convs = [name for name, m in mods if isinstance(m, torch.nn.Conv2d)]
    assert convs == TORCHVISION_CONV_IDX
    pools = [name for name, m in mods if isinstance(m, torch.nn.MaxPool2d)]
    assert pools == ["4", "9", "16", "23"]
    assert len(mods) == 29 and mods[-1][0] == "28"
    last = mods[-1][1]                                     # conv5_3, no ReLU / pool after it
    assert isinstance(last, torch.nn.Conv2d) and last.out_channels == 512
    assert all(isinstance(m, torch.nn.ReLU) for name, m in mods
               if name not in convs and name not in pools)
    x = torch.zeros(1, 3, 64, 96)
    with torch.inference_mode():
        assert model.encoder(x).shape == (1, 512, 4, 6)


def _numpy_netvlad(x: np.ndarray, w: np.ndarray, b: np.ndarray | None, c: np.ndarray) -> np.ndarray:
    """Textbook NetVLAD, loops over images, clusters and pixels. x (B, C, h, w), w (K, C),
    b (K,) or None, c (K, C) -> (B, K*C)."""
    out = []
    for fmap in x:
        desc = fmap.reshape(fmap.shape[0], -1).T                       # (N, C) local descriptors
        desc = desc / np.linalg.norm(desc, axis=1, keepdims=True)
        v = np.zeros_like(c)
        for i in range(len(desc)):
            logits = w @ desc[i] + (0.0 if b is None else b)
            a = np.exp(logits - logits.max())
            a /= a.sum()
            for k in range(len(c)):
                v[k] += a[k] * (desc[i] - c[k])
        v /= np.linalg.norm(v, axis=1, keepdims=True)                  # intra-normalisation
        v = v.ravel()
        out.append(v / np.linalg.norm(v))
    return np.stack(out)


@pytest.mark.parametrize("bias", [False, True])
def test_netvlad_layer_matches_numpy(bias):
    gen = torch.Generator().manual_seed(7 + bias)
    layer = nv.NetVLADLayer(num_clusters=5, dim=512, conv_bias=bias)
    with torch.no_grad():
        layer.conv.weight.copy_(torch.randn(5, 512, 1, 1, generator=gen) * 0.3)
        layer.centroids.copy_(torch.randn(5, 512, generator=gen) * 0.05)
        if bias:
            layer.conv.bias.copy_(torch.randn(5, generator=gen))
    x = torch.randn(2, 512, 3, 4, generator=gen)
    with torch.inference_mode():
        got = layer(x).numpy()
    sd = {k: v.double().numpy() for k, v in layer.state_dict().items()}
    want = _numpy_netvlad(x.double().numpy(), sd["conv.weight"][:, :, 0, 0], sd.get("conv.bias"),
                          sd["centroids"])
    assert got.shape == (2, 5 * 512)
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_whitened_model_matches_numpy(ckpt_white):
    model = nv.load_netvlad(ckpt_white, device="cpu")
    x = torch.randn(1, 3, 64, 48, generator=torch.Generator().manual_seed(2))
    with torch.inference_mode():
        fmap = model.encoder(x).double().numpy()
        got = model(x).numpy()
    sd = {k: v.double().numpy() for k, v in model.state_dict().items()}
    v = _numpy_netvlad(fmap, sd["pool.conv.weight"][:, :, 0, 0], None, sd["pool.centroids"])
    wv = v @ sd["whiten.weight"].T + sd["whiten.bias"]
    want = wv / np.linalg.norm(wv, axis=1, keepdims=True)
    assert got.shape == (1, 4096)
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_preprocessing_is_imagenet_normalised_grey(ckpt, greys):
    desc = nv.NetVLADDescriptor(ckpt, device="cpu")
    g = greys[2]
    rgb = np.repeat(g[None].astype(np.float64) / 255.0, 3, axis=0)
    x = (rgb - np.array(nv.IMAGENET_MEAN)[:, None, None]) / np.array(nv.IMAGENET_STD)[:, None, None]
    with torch.inference_mode():
        want = desc.model(torch.from_numpy(x[None]).float()).numpy()[0]
    np.testing.assert_allclose(desc(g), want, atol=1e-6)


def test_threads_restored_and_bad_inputs(ckpt, greys):
    desc = nv.NetVLADDescriptor(ckpt, device="cpu", num_threads=1)
    torch.set_num_threads(2)
    try:
        desc(greys[0])
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(1)
    with pytest.raises(ValueError, match="uint8"):
        desc(greys[0].astype(np.float32))
    with pytest.raises(ValueError, match="differ in size"):
        desc(greys[0], np.ones((10, 10), np.uint8))
    with pytest.raises(ValueError, match="too small"):
        desc(np.zeros((8, 64), np.uint8))
    with pytest.raises(ValueError, match="2 images but 1 masks"):
        desc.describe_batch(greys[:2], [None])


# ------------------------------------------------------------------------------ errors
def test_missing_file(tmp_path):
    path = tmp_path / "absent.pth"
    with pytest.raises(nv.NetVLADUnavailable, match="no such file") as err:
        nv.load_netvlad(path)
    assert str(path) in str(err.value)
    with pytest.raises(nv.NetVLADUnavailable, match="absent.pth"):
        nv.NetVLADDescriptor(path, device="cpu")


def test_random_bytes_are_not_a_checkpoint(tmp_path):
    path = tmp_path / "noise.pth"
    path.write_bytes(np.random.default_rng(1).bytes(4096))
    with pytest.raises(nv.NetVLADUnavailable, match="not a readable torch checkpoint") as err:
        nv.load_netvlad(path, device="cpu")
    assert str(path) in str(err.value)


def test_missing_centroids(ckpt, tmp_path):
    state = torch.load(ckpt, weights_only=True)
    del state["state_dict"]["pool.centroids"]
    path = tmp_path / "no_centroids.pth"
    torch.save(state, path)
    with pytest.raises(nv.NetVLADUnavailable, match="missing key 'pool.centroids'") as err:
        nv.load_netvlad(path, device="cpu")
    assert str(path) in str(err.value)


def test_mismatched_and_unexpected_keys(ckpt, tmp_path):
    state = torch.load(ckpt, weights_only=True)["state_dict"]
    bad = dict(state, **{"pool.centroids": torch.zeros(K, 256)})
    torch.save(bad, tmp_path / "shape.pth")
    with pytest.raises(nv.NetVLADUnavailable, match=r"'pool.centroids' has shape \(8, 256\)"):
        nv.load_netvlad(tmp_path / "shape.pth", device="cpu")
    # key checks come before shape checks: placeholder tensors keep the file small
    extra = {key: torch.zeros(1) for key in state} | {"encoder.30.weight": torch.zeros(1)}
    torch.save(extra, tmp_path / "extra.pth")
    with pytest.raises(nv.NetVLADUnavailable, match="unexpected key 'encoder.30.weight'"):
        nv.load_netvlad(tmp_path / "extra.pth", device="cpu")
    torch.save({"epoch": 1}, tmp_path / "nostate.pth")
    with pytest.raises(nv.NetVLADUnavailable, match="nostate.pth.*neither a state dict"):
        nv.load_netvlad(tmp_path / "nostate.pth", device="cpu")


def test_arbitrary_pickle_is_refused(tmp_path):
    path = tmp_path / "pickled.pth"
    torch.save({"state_dict": {"pool.centroids": torch.zeros(K, 512)}, "x": _NotAllowed()}, path)
    with pytest.raises(nv.NetVLADUnavailable, match="refusing to unpickle.*_NotAllowed") as err:
        nv.load_netvlad(path, device="cpu")
    assert str(path) in str(err.value)


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_without_cuda(ckpt):
    with pytest.raises(nv.NetVLADUnavailable, match="no CUDA device"):
        nv.load_netvlad(ckpt, device="cuda")
    assert nv.load_netvlad(ckpt, device="auto").encoder[0].weight.device.type == "cpu"


# ------------------------------------------------------------------------------ mask
@pytest.mark.parametrize("resize_px", [None, 48])
def test_mask_hides_the_outside(ckpt, resize_px):
    rng = np.random.default_rng(5)
    h = w = 64
    yy, xx = np.mgrid[:h, :w]
    mask = (((yy - 31.5) ** 2 + (xx - 31.5) ** 2) < 26 ** 2).astype(np.uint8) * 255
    a = rng.integers(0, 256, (h, w), dtype=np.uint8)
    b = a.copy()
    b[mask == 0] = rng.integers(0, 256, int((mask == 0).sum()), dtype=np.uint8)
    desc = nv.NetVLADDescriptor(ckpt, device="cpu", resize_px=resize_px)
    da, db = desc(a, mask), desc(b, mask)
    np.testing.assert_array_equal(da, db)
    assert not np.allclose(desc(a), desc(b), atol=1e-6)         # without the mask they differ
    c = a.copy()
    c[mask > 0] = 255 - c[mask > 0]
    assert not np.allclose(desc(c, mask), da, atol=1e-6)        # the inside still counts
    batch = desc.describe_batch([a, b, c], mask)                 # one mask for all
    np.testing.assert_allclose(batch[:2], np.stack([da, db]), atol=1e-5)
