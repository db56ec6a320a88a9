"""The attentive 3D CNN (section 4.2): shapes, MHRA against eq 15 written out, permutation
equivariance over cubes, and the pixel-control head's shortcuts against its full output."""

import math

import pytest
import torch
from torch import nn

from disastervc.common.algos.config import make_algo_config
from disastervc.common.models.mhra import MHRA
from disastervc.common.models.network import build_model

DIMS = (5, 8, 5)


@pytest.mark.parametrize("obs_shape", [(2, 10, 50, 50), (2, 5, 15, 15), (2, 3, 7, 9)])
@pytest.mark.parametrize(("use_mhra", "use_pc"), [(True, True), (False, False), (True, False), (False, True)])
def test_output_shapes(obs_shape, use_mhra, use_pc):
    torch.manual_seed(0)
    config = make_algo_config("drl-disastervc", use_mhra=use_mhra, use_pc=use_pc)
    net = build_model(obs_shape, 2, DIMS, config)
    out = net(torch.rand(3, *obs_shape))
    assert out.logits.shape == (3, 2, sum(DIMS))
    assert out.value.shape == (3,)
    assert out.hidden.shape == (3, config.fc_width)
    if use_pc:
        assert out.pc_q.shape == (3, 2, math.prod(DIMS), *net.pc_grid_shape)
        # pixel control scores the cells of the first convolution's output grid
        assert net.pc_grid_shape == tuple(net.conv1(torch.rand(1, *obs_shape)).shape[2:])
    else:
        assert out.pc_q is None
    assert isinstance(net.mhra1, MHRA) == use_mhra and isinstance(net.mhra2, MHRA) == use_mhra
    assert net(torch.rand(3, *obs_shape), compute_pc=False).pc_q is None


def test_default_scene_attends_over_a_coarse_grid():
    net = build_model((2, 10, 50, 50), 2, DIMS, make_algo_config("drl-disastervc"))
    assert net.pc_cell_shape == (2, 10, 10) and net.pc_grid_shape == (5, 5, 5)
    assert net.coarse_grid_shape == (3, 3, 3)


def test_wrong_observation_shape_is_rejected():
    net = build_model((2, 5, 15, 15), 2, DIMS, make_algo_config("impala"))
    with pytest.raises(ValueError, match="expected observations"):
        net(torch.zeros(1, 2, 10, 50, 50))


def reference_mhra(module: MHRA, tokens: torch.Tensor) -> torch.Tensor:
    """Eq 15 per head with explicit softmax, then concat, FC, shortcut and LayerNorm."""
    H, g = module.heads, module.head_dim
    qkv = tokens @ module.qkv.weight.T + module.qkv.bias
    q, k, v = qkv.split(H * g, dim=-1)
    heads = []
    for h in range(H):
        qh, kh, vh = (x[..., h * g:(h + 1) * g] for x in (q, k, v))
        weights = torch.softmax(qh @ kh.transpose(-1, -2) / math.sqrt(g), dim=-1)
        heads.append(weights @ vh)
    mixed = torch.cat(heads, dim=-1) @ module.out.weight.T + module.out.bias
    return nn.functional.layer_norm(tokens + mixed, (tokens.shape[-1],), module.norm.weight, module.norm.bias)


@pytest.mark.parametrize("heads", [1, 4, 16])
def test_mhra_matches_eq15_written_out(heads):
    torch.manual_seed(1)
    module = MHRA(channels=12, heads=heads, head_dim=3)
    features = torch.randn(2, 12, 2, 3, 4)
    out = module(features)
    assert out.shape == features.shape
    tokens = features.flatten(2).transpose(1, 2)
    expected = reference_mhra(module, tokens).transpose(1, 2).reshape(features.shape)
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-5)


def test_mhra_qkv_is_a_1x1x1_convolution():
    torch.manual_seed(2)
    module = MHRA(channels=6, heads=2, head_dim=4)
    conv = nn.Conv3d(6, 24, kernel_size=1)
    conv.weight.data = module.qkv.weight.data.reshape(24, 6, 1, 1, 1).clone()
    conv.bias.data = module.qkv.bias.data.clone()
    features = torch.randn(2, 6, 3, 3, 3)
    via_linear = module.qkv(features.flatten(2).transpose(1, 2))
    torch.testing.assert_close(via_linear, conv(features).flatten(2).transpose(1, 2), rtol=1e-5, atol=1e-5)


def test_permuting_cubes_permutes_the_mhra_output():
    torch.manual_seed(3)
    module = MHRA(channels=8, heads=4, head_dim=2)
    features = torch.randn(2, 8, 3, 4, 5)
    permutation = torch.randperm(3 * 4 * 5)
    permuted = features.flatten(2)[:, :, permutation].reshape(features.shape)
    out = module(features).flatten(2)
    out_of_permuted = module(permuted).flatten(2)
    torch.testing.assert_close(out_of_permuted, out[:, :, permutation], rtol=1e-5, atol=1e-5)
    # the attention really mixes cubes: changing one cube changes the others' outputs
    changed = features.clone()
    changed[:, :, 0, 0, 0] += 5.0
    assert not torch.allclose(module(changed).flatten(2)[:, :, 1:], out[:, :, 1:])


def test_pixel_control_shortcuts_agree_with_the_full_q():
    torch.manual_seed(4)
    net = build_model((2, 5, 15, 15), 2, DIMS, make_algo_config("drl-disastervc"))
    out = net(torch.rand(4, 2, 5, 15, 15))
    head = net.pixel_control
    moves = torch.randint(0, math.prod(DIMS), (4, 2))
    taken = head.q_for_moves(out.hidden, moves)
    gathered = out.pc_q.gather(2, moves.reshape(4, 2, 1, 1, 1, 1).expand(4, 2, 1, *net.pc_grid_shape)).squeeze(2)
    torch.testing.assert_close(taken, gathered, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(head.max_q(out.hidden), out.pc_q.max(dim=2).values, rtol=1e-5, atol=1e-5)
    # dueling: the advantage is centred, so the mean Q over moves is the value stream
    value, _ = head._streams(out.hidden)  # (B, cells, U, 1)
    torch.testing.assert_close(out.pc_q.mean(dim=2), value.squeeze(-1).transpose(1, 2).reshape(
        4, 2, *net.pc_grid_shape), rtol=1e-5, atol=1e-5)


def test_more_heads_mean_more_parameters():
    counts = [sum(p.numel() for p in build_model((2, 5, 15, 15), 2, DIMS, make_algo_config(
        "drl-disastervc", heads=h)).parameters()) for h in (1, 4, 16)]
    assert counts[0] < counts[1] < counts[2]
