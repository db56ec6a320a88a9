"""The attentive 3D CNN (section 4.2): shapes, MHRA against eq 15 written out, permutation
equivariance over cubes, and the pixel-control head's shortcuts against its full output."""

import math

import pytest
import torch
from torch import nn

from disastervc.common.algos.config import make_algo_config
from disastervc.common.models.mhra import MHRA, cube_coordinates
from disastervc.common.models.network import build_model

DIMS = (5, 8, 5)


@pytest.mark.parametrize("obs_shape", [(2, 10, 50, 50), (2, 5, 15, 15), (2, 3, 7, 9)])
@pytest.mark.parametrize(("use_mhra", "use_pc"), [(True, True), (False, False), (True, False), (False, True)])
def test_output_shapes(obs_shape, use_mhra, use_pc):
    torch.manual_seed(0)
    config = make_algo_config("drl-disastervc", use_mhra=use_mhra, use_pc=use_pc, architecture="paper")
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


@pytest.mark.parametrize("obs_shape", [(2, 10, 50, 50), (2, 5, 15, 15), (2, 3, 7, 9)])
@pytest.mark.parametrize(("use_mhra", "use_pc"), [(True, True), (False, False), (True, False), (False, True)])
def test_ego_output_shapes(obs_shape, use_mhra, use_pc):
    torch.manual_seed(0)
    config = make_algo_config("drl-disastervc", use_mhra=use_mhra, use_pc=use_pc)
    net = build_model(obs_shape, 2, DIMS, config)
    obs = torch.zeros(3, *obs_shape)
    obs[:, 0, 0, 0, 0], obs[:, 0, -1, -1, -1] = 1.0, 0.5  # UV 0 and UV 1 in opposite corners
    out = net(obs)
    assert out.logits.shape == (3, 2, math.prod(DIMS))
    assert out.value.shape == (3,) and out.hidden.shape == (3, config.fc_width)
    if use_pc:
        assert out.pc_q.shape == (3, 2, math.prod(DIMS), *net.pc_grid_shape)
    else:
        assert out.pc_q is None
    assert (net.local.mhra is not None) == use_mhra and (net.globe.mhra is not None) == use_mhra


def test_default_scene_attends_over_a_coarse_grid():
    net = build_model((2, 10, 50, 50), 2, DIMS, make_algo_config("drl-disastervc", architecture="paper"))
    assert net.pc_cell_shape == (2, 10, 10) and net.pc_grid_shape == (5, 5, 5)
    assert net.coarse_grid_shape == (3, 3, 3)


def test_wrong_observation_shape_is_rejected():
    net = build_model((2, 5, 15, 15), 2, DIMS, make_algo_config("impala", architecture="paper"))
    with pytest.raises(ValueError, match="expected observations"):
        net(torch.zeros(1, 2, 10, 50, 50))


def reference_mhra(module: MHRA, tokens: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
    """Eq 15 per head with explicit softmax on [LN(e), pos], then concat, FC and the shortcut."""
    H, g = module.heads, module.head_dim
    normed = nn.functional.layer_norm(tokens, (tokens.shape[-1],), module.norm.weight, module.norm.bias)
    inputs = torch.cat([normed, positions.expand(tokens.shape[0], -1, -1)], dim=-1)
    qkv = inputs @ module.qkv.weight.T + module.qkv.bias
    q, k, v = qkv.split(H * g, dim=-1)
    heads = []
    for h in range(H):
        qh, kh, vh = (x[..., h * g:(h + 1) * g] for x in (q, k, v))
        weights = torch.softmax(qh @ kh.transpose(-1, -2) / math.sqrt(g), dim=-1)
        heads.append(weights @ vh)
    return tokens + torch.cat(heads, dim=-1) @ module.out.weight.T + module.out.bias


def trained_looking(module: MHRA) -> MHRA:
    """The output projection starts at zero (the module is the identity); give it weights."""
    nn.init.normal_(module.out.weight, std=0.5)
    nn.init.normal_(module.out.bias, std=0.5)
    return module


def test_untrained_mhra_is_the_identity():
    module = MHRA(channels=8, heads=2, head_dim=4)
    features = torch.randn(3, 8, 2, 3, 4)
    torch.testing.assert_close(module(features), features)


def test_cube_coordinates_span_each_axis_in_flatten_order():
    positions = cube_coordinates((2, 3, 1))
    assert positions.shape == (6, 3)
    torch.testing.assert_close(positions[:, 0], torch.tensor([-1.0, -1, -1, 1, 1, 1]))
    torch.testing.assert_close(positions[:, 1], torch.tensor([-1.0, 0, 1, -1, 0, 1]))
    assert torch.all(positions[:, 2] == 0)  # a one-cube axis sits at its centre


@pytest.mark.parametrize("heads", [1, 4, 16])
def test_mhra_matches_eq15_written_out(heads):
    torch.manual_seed(1)
    module = trained_looking(MHRA(channels=12, heads=heads, head_dim=3))
    features = torch.randn(2, 12, 2, 3, 4)
    out = module(features)
    assert out.shape == features.shape
    tokens = features.flatten(2).transpose(1, 2)
    expected = reference_mhra(module, tokens, cube_coordinates((2, 3, 4))).transpose(1, 2).reshape(features.shape)
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-5)


def test_mhra_qkv_is_a_1x1x1_convolution():
    torch.manual_seed(2)
    module = MHRA(channels=6, heads=2, head_dim=4)
    conv = nn.Conv3d(9, 24, kernel_size=1)  # 6 feature channels and the 3 coordinates of each cube
    conv.weight.data = module.qkv.weight.data.reshape(24, 9, 1, 1, 1).clone()
    conv.bias.data = module.qkv.bias.data.clone()
    features = torch.randn(2, 9, 3, 3, 3)
    via_linear = module.qkv(features.flatten(2).transpose(1, 2))
    torch.testing.assert_close(via_linear, conv(features).flatten(2).transpose(1, 2), rtol=1e-5, atol=1e-5)


def test_permuting_cubes_with_their_coordinates_permutes_the_mhra_output():
    torch.manual_seed(3)
    module = trained_looking(MHRA(channels=8, heads=4, head_dim=2))
    tokens = torch.randn(2, 60, 8)
    positions = cube_coordinates((3, 4, 5))
    permutation = torch.randperm(60)
    out = module.forward_tokens(tokens, positions)
    out_of_permuted = module.forward_tokens(tokens[:, permutation], positions[permutation])
    torch.testing.assert_close(out_of_permuted, out[:, permutation], rtol=1e-5, atol=1e-5)
    # the positions are an input: the same cubes at other places give other outputs
    assert not torch.allclose(module.forward_tokens(tokens[:, permutation], positions), out[:, permutation])
    # the attention really mixes cubes: changing one cube changes the others' outputs (a new vector, not
    # a shift of all its channels, which the branch's LayerNorm takes out again, leaving only rounding)
    changed = tokens.clone()
    changed[:, 0] = 3.0 * torch.randn(2, 8)
    moved = (module.forward_tokens(changed, positions)[:, 1:] - out[:, 1:]).abs().amax()
    assert moved > 1e-3
    with pytest.raises(ValueError, match="positions must be"):
        module.forward_tokens(tokens, positions[:-1])


def test_pixel_control_shortcuts_agree_with_the_full_q():
    torch.manual_seed(4)
    net = build_model((2, 5, 15, 15), 2, DIMS, make_algo_config("drl-disastervc", architecture="paper"))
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


@pytest.mark.parametrize("arch", ["paper", "ego"])
def test_more_heads_mean_more_parameters(arch):
    counts = [sum(p.numel() for p in build_model((2, 5, 15, 15), 2, DIMS, make_algo_config(
        "drl-disastervc", heads=h, architecture=arch)).parameters()) for h in (1, 4, 16)]
    assert counts[0] < counts[1] < counts[2]
