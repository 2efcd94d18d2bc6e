"""Model shapes and sizes (the paper's hyperparameters F=64, N=2, R=4, K=3, T=10, C=8)."""

import torch

from odomlearn.common.learning.model import ModelConfig, build_model, parameter_count


def test_output_shape_and_parameter_count():
    m = build_model(ModelConfig())
    assert m(torch.zeros(5, 10, 8)).shape == (5, 3)
    # stem 256 + 2 × (res conv 12,352 + SE 2,128 + reduction 16,512) + head (3·8·64·3 + 3) = 66,851
    assert parameter_count(m) == 66_851


def test_se_block_is_attention_on_filters():
    m = build_model(ModelConfig())
    se = m.rrms[0][0].se
    assert se.fc1.out_features == 64 // 4 and se.fc2.out_features == 64


def test_temporal_reduction():
    m = build_model(ModelConfig())
    f = torch.relu(m.stem(torch.zeros(1, 1, 10, 8)))
    assert f.shape == (1, 64, 10, 8)  # channels C kept apart from filters F
    assert m.rrms[0](f).shape == (1, 64, 5, 8)
    assert m.rrms(f).shape == (1, 64, 3, 8)


def test_ffnn_baseline():
    m = build_model(ModelConfig(arch="ffnn"))
    assert m(torch.zeros(2, 10, 8)).shape == (2, 3)


def test_seeded_initialisation_is_reproducible():
    a, b = build_model(seed=1), build_model(seed=1)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))
