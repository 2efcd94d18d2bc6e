"""The ONNX Runtime backend against torch: the parameter layout, the graph of both architectures, the
probe check on load, and snapshot verification without torch (a subprocess where `import torch` fails)."""

import subprocess
import sys

import numpy as np
import pytest
import torch

from odomlearn.common.learning.config import tensor_shapes
from odomlearn.common.learning.model import ModelConfig, TorchNet, build_model
from odomlearn.common.learning.normalization import Normalizer
from odomlearn.common.learning.onnx_graph import OnnxNet, build_graph
from odomlearn.common.learning.predictor import Predictor
from odomlearn.common.learning.snapshot import (
    PROBE_TOLERANCE,
    SnapshotError,
    checksum,
    make_tensor,
    tensor_array,
    to_snapshot,
    unsigned_fields,
    verify,
)
from odomlearn.common.wire import codec
from odomlearn.common.wire.messages import WeightSnapshot

CONFIGS = [
    ModelConfig(),
    ModelConfig(prior="none", F=16, N=1, K=5, T=12, R=2),
    ModelConfig(arch="ffnn"),
    ModelConfig(arch="ffnn", prior="wheel", layers=2, hidden=32),
]
IDS = ["remnet2d", "remnet2d-small", "ffnn", "ffnn-small"]


def random_model(cfg: ModelConfig, seed: int = 0) -> torch.nn.Module:
    """Default init plus noise on every tensor, so the zero-initialised head is not zero any more."""
    model = build_model(cfg, seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    return model.eval()


def norm_for(cfg: ModelConfig) -> Normalizer:
    return Normalizer(
        np.linspace(-0.5, 0.5, cfg.C).astype(np.float32),
        np.linspace(0.05, 1.5, cfg.C).astype(np.float32),
        np.array([0.01, 0.0, 0.002], np.float32),
        np.array([0.01, 0.002, 0.004], np.float32),
    )


def snapshot_of(cfg: ModelConfig, seed: int = 0, robot: str = "r") -> WeightSnapshot:
    return to_snapshot(random_model(cfg, seed), cfg, norm_for(cfg), robot=robot, version=3, step=1, samples_seen=1)


def resign(snap: WeightSnapshot, **update) -> WeightSnapshot:
    """A snapshot changed and given a matching checksum: what a consistent but different trainer sends."""
    changed = snap.model_copy(update=update)
    return changed.model_copy(update={"checksum": checksum(unsigned_fields(changed))})


@pytest.mark.parametrize("cfg", CONFIGS, ids=IDS)
def test_tensor_shapes_are_the_torch_state_dict(cfg):
    state = build_model(cfg).state_dict()
    assert list(tensor_shapes(cfg).items()) == [(k, tuple(v.shape)) for k, v in state.items()]


@pytest.mark.parametrize("cfg", CONFIGS, ids=IDS)
def test_onnx_graph_computes_the_torch_network(cfg):
    model = random_model(cfg)
    params = {k: v.numpy() for k, v in model.state_dict().items()}
    onnx_net, torch_net = OnnxNet(build_graph(cfg, params)), TorchNet(model)
    x = np.random.default_rng(0).standard_normal((7, cfg.T, cfg.C)).astype(np.float32)
    for batch in (x, x[:1]):
        want = torch_net(batch)
        assert np.abs(want).max() > 0.01  # a network that really computes something
        np.testing.assert_allclose(onnx_net(batch), want, atol=1e-5, rtol=0)


@pytest.mark.parametrize("cfg", CONFIGS[::2], ids=IDS[::2])
def test_both_backends_pass_the_probe_and_agree(cfg):
    snap = codec.decode(codec.encode(snapshot_of(cfg)), codec.encoding_for(WeightSnapshot), WeightSnapshot)
    onnx_p, torch_p = (Predictor.from_snapshot(snap, cfg, backend=b) for b in ("onnx", "torch"))
    assert (onnx_p.backend, torch_p.backend, onnx_p.version) == ("onnx", "torch", 3)
    v = verify(snap)
    assert v.probe.shape == (4, cfg.T, cfg.C)
    assert onnx_p.check_probe(v.probe, v.probe_output) <= PROBE_TOLERANCE
    windows = v.probe + np.random.default_rng(1).normal(0, 0.1, v.probe.shape).astype(np.float32)
    np.testing.assert_allclose(onnx_p.predict_batch(windows), torch_p.predict_batch(windows), atol=1e-6, rtol=0)
    np.testing.assert_allclose(onnx_p.predict(windows[0]), torch_p.predict(windows[0]), atol=1e-6, rtol=0)


@pytest.mark.parametrize("backend", ["onnx", "torch"])
def test_a_standstill_window_gives_no_motion(backend):
    """The network alone moves at rest (its targets' mean); the predictor gives δx = 0 when the
    newest sample's wheels stand still, unless the gyro turns (stuck wheel data, not a standstill)."""
    cfg = ModelConfig()
    p = Predictor.from_snapshot(snapshot_of(cfg), cfg, backend=backend)
    w = np.random.default_rng(2).normal(0, 0.3, (3, cfg.T, cfg.C)).astype(np.float32)
    w[:, -1, 0:2] = [[0.0, 0.0], [0.0009, -0.0009], [0.0, 0.0]]  # v_l, v_r [m/s]
    w[:, -1, 7] = [0.01, -0.02, 0.3]  # wz [rad/s]: the last one turns
    d = p.predict_batch(w)
    assert np.all(d[:2] == 0.0) and np.all(p.predict(w[0]) == 0.0)
    assert np.linalg.norm(d[2]) > 1e-4
    w[:, -1, 0:2] = 0.2  # driving: the network's δx, not zero
    assert np.all(np.linalg.norm(p.predict_batch(w)[:, :2], axis=1) > 1e-3)


def test_a_snapshot_that_does_not_reproduce_its_probe_is_refused():
    cfg = ModelConfig()
    snap = snapshot_of(cfg)
    out = tensor_array(snap.probe_output).copy()
    out[2, 2] += 1e-4  # 0.1 mrad: what a trainer with different pre-processing would have computed
    wrong_output = resign(snap, probe_output=make_tensor("probe_output", out, "<f8"))
    other_weights = resign(snap, tensors=snapshot_of(cfg, seed=5).tensors)  # weights without their probe
    for bad in (wrong_output, other_weights):
        for backend in ("onnx", "torch"):
            with pytest.raises(SnapshotError) as e:
                Predictor.from_snapshot(bad, cfg, backend=backend)
            assert e.value.reason == "probe_mismatch"
    # The probe is covered by the checksum: changing it without re-signing is a bad checksum.
    with pytest.raises(SnapshotError) as e:
        verify(snap.model_copy(update={"probe_output": make_tensor("probe_output", out, "<f8")}))
    assert e.value.reason == "bad_checksum"
    too_many = dict(probe=make_tensor("probe", np.zeros((65, 10, 8))), probe_output=make_tensor("o", np.zeros((65, 3))))
    for bad_probe in (dict(probe=make_tensor("probe", np.zeros((4, 9, 8)))), too_many):
        with pytest.raises(SnapshotError) as e:
            verify(resign(snap, **bad_probe))
        assert e.value.reason == "bad_probe"


TORCH_FREE = """
import sys

class NoTorch:  # any `import torch` now raises ImportError
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError(f"{name} is blocked: this process must run without torch")

sys.meta_path.insert(0, NoTorch())
from odomlearn.common.learning.predictor import Predictor
from odomlearn.common.learning.snapshot import verify
from odomlearn.common.wire import codec
from odomlearn.common.wire.messages import WeightSnapshot
import odomlearn.services.inference.node, odomlearn.services.sensor_bridge.node
import odomlearn.services.metrics.node, odomlearn.services.recorder.node, odomlearn.services.router.node
snap = codec.decode(open(sys.argv[1], "rb").read(), codec.encoding_for(WeightSnapshot), WeightSnapshot)
p = Predictor.from_snapshot(snap)
assert "torch" not in sys.modules
print(p.backend, *p.predict(verify(snap).probe[1]).tolist())
"""


@pytest.mark.integration  # spawns a process
def test_verification_and_onnx_inference_need_no_torch(tmp_path):
    cfg = ModelConfig()
    snap = snapshot_of(cfg)
    path = tmp_path / "snap.msgpack"
    path.write_bytes(codec.encode(snap))
    out = subprocess.run([sys.executable, "-c", TORCH_FREE, str(path)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    backend, *delta = out.stdout.split()
    assert backend == "onnx"
    np.testing.assert_allclose([float(v) for v in delta], tensor_array(snap.probe_output)[1], atol=PROBE_TOLERANCE)
