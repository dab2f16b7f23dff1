"""Inference backends of VideoPredictor: every backend reproduces the step-by-step eager
reference (images, states, kernels, masks, flows) on random inputs, at several M and H; the
on-disk cache is reused, and a stale, foreign or truncated artefact is rebuilt, not trusted;
bad backend names and missing packages give one-line errors."""
from __future__ import annotations

import importlib.util
import time
import warnings

import numpy as np
import pytest
import torch

from vfmpc.model import CDNA, CDNAConfig, VideoPredictor, apply_cdna
from vfmpc.model import backends as backends_module
from vfmpc.model.backends import BACKEND_CHOICES, BackendUnavailable, missing_requirement
from vfmpc.model.cdna import apply_cdna_shifted

HAVE_ONNX = missing_requirement("onnx", torch.device("cpu")) is None
HAVE_COMPILER = missing_requirement("compiled", torch.device("cpu")) is None
FIELDS = ("images", "states", "kernels", "masks", "flows")


def make_model(seed: int = 0, **config) -> CDNA:
    torch.manual_seed(seed)
    model = CDNA(CDNAConfig(**{"image_size": 16, "width": 0.25, **config}))
    with torch.no_grad():  # sharper heads than the random init: varied masks and kernels
        for head in ("kernel_head", "mask_head", "flow_head"):
            if hasattr(model, head):
                getattr(model, head).weight.mul_(20.0)
    return model


def inputs(seed: int, m: int, horizon: int, size: int = 16):
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (2, size, size, 3), dtype=np.uint8)
    states = rng.normal(size=(2, 3)).astype(np.float32)
    actions = rng.uniform(-1, 1, (m, horizon, 2)).astype(np.float32)
    return images, states, actions


def assert_same_prediction(got, expected, atol=1e-4):
    for name in FIELDS:
        a, b = getattr(got, name), getattr(expected, name)
        if b is None:
            assert a is None, name
            continue
        assert a.dtype == np.float32 and a.flags.c_contiguous and a.shape == b.shape, name
        np.testing.assert_allclose(a, b, atol=atol, rtol=0, err_msg=name)


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("VFMPC_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "inductor"))
    return tmp_path / "cache"


def test_shifted_operator_equals_grouped_convolution():
    gen = torch.Generator().manual_seed(0)
    image = torch.rand(4, 3, 12, 12, generator=gen)
    kernels = torch.rand(4, 5, 5, 5, generator=gen)
    kernels = kernels / kernels.sum(dim=(2, 3), keepdim=True)
    masks = torch.rand(4, 6, 12, 12, generator=gen).softmax(dim=1)
    torch.testing.assert_close(apply_cdna_shifted(image, kernels, masks), apply_cdna(image, kernels, masks),
                               atol=1e-6, rtol=0)


@pytest.mark.parametrize("transform", ["cdna", "dna"])
def test_eager_backend_equals_step_by_step_reference(transform):
    pred = VideoPredictor(make_model(1, transform=transform), device="cpu", backend="eager")
    for m, horizon in ((1, 1), (5, 3)):
        images, states, actions = inputs(m, m, horizon)
        assert_same_prediction(pred.predict_flows(images, states, actions),
                               pred.predict_flows(images, states, actions, share_context=False), atol=1e-5)


def test_unknown_backend_lists_the_available_ones():
    with pytest.raises(ValueError) as err:
        VideoPredictor(make_model(), device="cpu", backend="tensorrt")
    for name in BACKEND_CHOICES:
        assert name in str(err.value)
    from vfmpc.model import load_predictor

    with pytest.raises(ValueError, match="backend must be one of"):
        load_predictor("default", backend="fast")


def test_missing_package_names_the_package_and_the_extra(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "onnxruntime" else real(name, *a))
    with pytest.raises(BackendUnavailable) as err:
        VideoPredictor(make_model(), device="cpu", backend="onnx")
    message = str(err.value)
    assert "\n" not in message and "onnxruntime" in message and "vfmpc[onnx]" in message


def test_auto_respects_vfmpc_backend_and_validates_it(monkeypatch):
    monkeypatch.setenv("VFMPC_BACKEND", "eager")
    assert VideoPredictor(make_model(), device="cpu", backend="auto").backend == "eager"
    monkeypatch.setenv("VFMPC_BACKEND", "warp")
    with pytest.raises(ValueError, match="backend must be one of"):
        VideoPredictor(make_model(), device="cpu", backend="auto")


def test_auto_skips_a_backend_that_cannot_run(monkeypatch):
    monkeypatch.delenv("VFMPC_BACKEND", raising=False)
    monkeypatch.setattr(backends_module, "missing_requirement", lambda name, device: f"no {name} here")
    pred = VideoPredictor(make_model(), device="cpu", backend="auto")
    assert pred.backend == "eager"
    images, states, actions = inputs(0, 3, 2)
    assert_same_prediction(pred.predict_flows(images, states, actions),
                           pred.predict_flows(images, states, actions, share_context=False), atol=1e-5)


def test_a_failing_build_falls_back_to_eager_with_a_warning(cache, monkeypatch):
    """A named artefact backend whose build fails still answers, through eager, and says so."""

    def broken_build(self, path, horizon):
        raise RuntimeError("compiler exploded")

    monkeypatch.setattr(backends_module.OnnxBackend, "build", broken_build)
    monkeypatch.setattr(backends_module.CompiledBackend, "build", broken_build)
    monkeypatch.setattr(backends_module, "missing_requirement", lambda name, device: None)
    pred = VideoPredictor(make_model(2), device="cpu", backend="compiled")
    images, states, actions = inputs(2, 4, 2)
    with pytest.warns(RuntimeWarning, match="compiler exploded.*running eager"):
        out = pred.predict_flows(images, states, actions)
    assert_same_prediction(out, pred.predict_flows(images, states, actions, share_context=False), atol=1e-5)


def test_a_verified_artefact_loads_unchecked_until_its_bytes_change(cache, monkeypatch):
    """The check against eager runs after a build and for a file whose bytes differ from its
    stamp; a warm start of the stamped file runs none. (A stand-in artefact whose runner is
    eager, so that the test needs no compiler.)"""
    checks: list[str] = []
    real_verify = backends_module.ArtefactBackend.verify

    def counting_verify(self, runner, horizon):
        checks.append("verify")
        return real_verify(self, runner, horizon)

    def fake_build(self, path, horizon):
        path.write_bytes(b"artefact for H=%d" % horizon)

    def fake_load(self, path):
        if not path.read_bytes().startswith(b"artefact"):
            raise RuntimeError("not an artefact")
        return lambda *inputs: backends_module.EagerBackend(self.reference)(*inputs)

    monkeypatch.setattr(backends_module, "missing_requirement", lambda name, device: None)
    monkeypatch.setattr(backends_module.CompiledBackend, "build", fake_build)
    monkeypatch.setattr(backends_module.CompiledBackend, "load", fake_load)
    monkeypatch.setattr(backends_module.ArtefactBackend, "verify", counting_verify)

    def start() -> VideoPredictor:
        pred = VideoPredictor(make_model(7), device="cpu", backend="compiled")
        pred._backend.announce = lambda msg: None
        pred.prepare(1)
        assert pred.backend_for(1) == "compiled"
        return pred

    path = start()._backend.artefact_path(1)
    assert checks == ["verify"] and path.with_name(path.name + ".verified").exists()
    start()
    assert checks == ["verify"]  # warm: trusted by its stamp
    path.write_bytes(b"artefact for H=1, edited")
    start()
    assert checks == ["verify"] * 2  # other bytes: checked again (they agree here), stamped anew
    start()
    assert checks == ["verify"] * 2
    path.write_bytes(b"garbage")
    with pytest.warns(RuntimeWarning, match="stale or corrupt"):
        start()  # fails to load: removed and built again
    assert checks == ["verify"] * 3


def test_the_artefact_name_changes_with_the_network_source_and_the_build_settings(cache, monkeypatch):
    monkeypatch.setattr(backends_module, "missing_requirement", lambda name, device: None)
    backend = VideoPredictor(make_model(), device="cpu", backend="compiled")._backend
    name = backend.artefact_path(1)
    backend.graph_digest = "edited"
    assert backend.artefact_path(1) != name
    backend.graph_digest = backends_module.graph_source_digest()
    assert backend.artefact_path(1) == name
    monkeypatch.setitem(backends_module.INDUCTOR_CONFIGS, "max_autotune", True)
    assert backend.artefact_path(1) != name


ARTEFACT_BACKENDS = [
    pytest.param("compiled", marks=[pytest.mark.slow, pytest.mark.skipif(not HAVE_COMPILER, reason="no C++ compiler")]),
    pytest.param("onnx", marks=[pytest.mark.slow, pytest.mark.skipif(not HAVE_ONNX, reason="vfmpc[onnx] not installed")]),
]


@pytest.mark.parametrize("backend", ARTEFACT_BACKENDS)
def test_artefact_backend_equals_eager_and_is_cached(backend, cache):
    """CDNA model: equal to the reference at the planner's two sample sizes, at M = 21 and at
    M = 1; a horizon not prepared is built on demand; a second predictor loads from the cache
    without building; a truncated or foreign artefact fails the check on load and is removed
    (then built again, as on the first run), never trusted."""
    model = make_model(3)
    messages: list[str] = []
    pred = VideoPredictor(model, device="cpu", backend=backend)
    pred._backend.announce = messages.append
    built = pred.prepare(1, samples=(40, 20))
    assert built > 0 and any("M=40 and M=20 at H=1" in m for m in messages)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for m, horizon in ((40, 1), (20, 1), (21, 1), (1, 1), (6, 2)):  # H = 2: not prepared, built now
            images, states, actions = inputs(10 + m, m, horizon)
            assert_same_prediction(pred.predict_flows(images, states, actions),
                                   pred.predict_flows(images, states, actions, share_context=False))
    assert not [w for w in caught if "vfmpc:" in str(w.message)]  # served by the backend, never by eager
    assert pred.backend_for(2) == backend
    files = sorted(f for f in cache.glob(f"{backend}-H*") if not f.name.endswith(".verified"))
    assert [f.name.split("-")[1] for f in files] == ["H1", "H2"]
    assert all(f.with_name(f.name + ".verified").exists() for f in files)  # checked once, stamped

    # Cached: a new predictor of the same weights builds nothing and starts at once.
    again = VideoPredictor(make_model(3), device="cpu", backend=backend)
    again._backend.announce = messages.append
    count = len(messages)
    start = time.perf_counter()
    assert again.prepare(1) == 0.0
    assert len(messages) == count and time.perf_counter() - start < 10
    images, states, actions = inputs(5, 7, 1)
    assert_same_prediction(again.predict_flows(images, states, actions),
                           again.predict_flows(images, states, actions, share_context=False))

    # Truncated, and foreign (another model's artefact under this model's name).
    h1 = files[0]
    other = VideoPredictor(make_model(4), device="cpu", backend=backend)
    foreign = other._backend.artefact_path(1)
    assert foreign != h1
    foreign.write_bytes(h1.read_bytes())  # built from model 3's weights
    with pytest.warns(RuntimeWarning, match="stale or corrupt.*differs from eager"):
        assert other._backend._load_verified(foreign, 1) is None
    assert not foreign.exists()
    h1.write_bytes(h1.read_bytes()[:100])
    with pytest.warns(RuntimeWarning, match="stale or corrupt"):
        assert again._backend._load_verified(h1, 1) is None
    assert not h1.exists()


@pytest.mark.parametrize("backend", ARTEFACT_BACKENDS)
def test_artefact_backend_dna_flows_equal_eager(backend, cache):
    pred = VideoPredictor(make_model(5, transform="dna", kernel_norm="softmax"), device="cpu", backend=backend)
    pred._backend.announce = lambda msg: None
    images, states, actions = inputs(6, 9, 1)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = pred.predict_flows(images, states, actions)
    assert not [w for w in caught if "vfmpc:" in str(w.message)]  # built and run by the backend
    assert pred.backend_for(1) == backend
    assert out.flows is not None and out.kernels is None
    assert_same_prediction(out, pred.predict_flows(images, states, actions, share_context=False))


@pytest.mark.parametrize("command", [["eval", "--limit", "1"], ["demo", "--no-gif"], ["model-eval", "--tasks", "default"]])
def test_cli_rejects_a_bad_backend_in_one_line(command, capsys, tmp_path):
    from vfmpc.cli import main

    extra = ["--json", str(tmp_path / "x.json")] if command[0] == "model-eval" else []
    extra += ["--out", str(tmp_path / "demo")] if command[0] == "demo" else []
    assert main([*command, *extra, "--backend", "turbo"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"vfmpc {command[0]}: error: backend must be one of auto, eager")


def test_cli_names_the_missing_package(capsys, monkeypatch):
    from vfmpc.cli import main

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "onnxruntime" else real(name, *a))
    assert main(["eval", "--limit", "1", "--backend", "onnx"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["vfmpc eval: error: backend 'onnx' needs the package onnxruntime: pip install 'vfmpc[onnx]'"]
