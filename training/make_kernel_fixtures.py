"""Generate tests/fixtures/kernels.safetensors: PyTorch reference outputs for the CPU kernels
of crates/visionnet-core/src/kernels (checked by tests/kernels.rs).

Run from the repository root:  python3 training/make_kernel_fixtures.py
Seed 20240611, float32 throughout. Each case `<kind>.<case>` stores its tensors as
`<kind>.<case>.<tensor>`; its parameters (stride, padding, groups, ...) are a JSON object in
the safetensors metadata under the key `<kind>.<case>`.
"""

import json
from pathlib import Path

import torch
from safetensors.torch import save_file

SEED = 20240611
OUT = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "kernels.safetensors"

tensors: dict[str, torch.Tensor] = {}
meta: dict[str, str] = {"seed": str(SEED), "generator": "training/make_kernel_fixtures.py"}


def put(key: str, params: dict, **arrays: torch.Tensor) -> None:
    meta[key] = json.dumps(params)
    for name, t in arrays.items():
        tensors[f"{key}.{name}"] = t.detach().contiguous().to(torch.float32)


def conv_case(key, n, cin, cout, h, w, k, stride, padding, groups, bias):
    conv = torch.nn.Conv2d(cin, cout, k, stride, padding, groups=groups, bias=bias)
    x = torch.randn(n, cin, h, w)
    arrays = dict(input=x, weight=conv.weight, output=conv(x))
    if bias:
        arrays["bias"] = conv.bias
    put(key, dict(stride=stride, padding=padding, groups=groups), **arrays)


def deconv_case(key, n, cin, cout, h, w, k, stride, padding, bias):
    deconv = torch.nn.ConvTranspose2d(cin, cout, k, stride, padding, bias=bias)
    x = torch.randn(n, cin, h, w)
    arrays = dict(input=x, weight=deconv.weight, output=deconv(x))
    if bias:
        arrays["bias"] = deconv.bias
    put(key, dict(stride=stride, padding=padding), **arrays)


def main() -> None:
    torch.manual_seed(SEED)
    with torch.no_grad():
        conv_case("conv.k3s1p1_bias", 2, 3, 5, 13, 11, 3, 1, 1, 1, True)
        conv_case("conv.k3s2p1", 1, 4, 6, 13, 11, 3, 2, 1, 1, False)
        conv_case("conv.k3s2p0_odd", 3, 8, 12, 12, 13, 3, 2, 0, 1, False)
        conv_case("conv.k3s1p0_groups2", 2, 4, 6, 9, 7, 3, 1, 0, 2, True)
        conv_case("conv.depthwise", 2, 8, 8, 13, 11, 3, 1, 1, 8, True)
        conv_case("conv.depthwise_s2", 1, 8, 8, 12, 9, 3, 2, 1, 8, False)
        conv_case("conv.groups4_mult2", 2, 4, 8, 7, 6, 3, 1, 1, 4, True)
        conv_case("conv.k1s2", 2, 8, 16, 9, 9, 1, 2, 0, 1, False)
        conv_case("conv.k1s1_bias", 2, 5, 7, 6, 5, 1, 1, 0, 1, True)
        conv_case("conv.k5s1p2", 1, 3, 4, 10, 9, 5, 1, 2, 1, True)
        # Several pixel tiles per image (im2col tile = 448 columns for K = 144).
        conv_case("conv.tiled", 1, 16, 8, 24, 23, 3, 1, 1, 1, True)

        deconv_case("deconv.k4s2p1_bias", 2, 4, 3, 5, 7, 4, 2, 1, True)
        deconv_case("deconv.k4s2p1", 1, 8, 4, 8, 8, 4, 2, 1, False)
        deconv_case("deconv.k4s2p1_many_out", 2, 4, 20, 3, 4, 4, 2, 1, True)
        deconv_case("deconv.k3s2p0_odd", 3, 6, 5, 3, 5, 3, 2, 0, True)
        deconv_case("deconv.k3s1p1", 1, 5, 6, 7, 6, 3, 1, 1, False)

        for key, batch, fin, fout, bias in [
            ("linear.bias", 5, 48, 64, True),
            ("linear.many_rows", 37, 12, 10, False),
            ("linear.one_row", 1, 48, 96, True),
        ]:
            lin = torch.nn.Linear(fin, fout, bias=bias)
            x = torch.randn(batch, fin)
            arrays = dict(input=x, weight=lin.weight, output=lin(x))
            if bias:
                arrays["bias"] = lin.bias
            put(key, {}, **arrays)

        for key, bias, stride in [("bn.no_bias", False, 2), ("bn.bias", True, 1)]:
            conv = torch.nn.Conv2d(6, 8, 3, stride, 1, bias=bias)
            bn = torch.nn.BatchNorm2d(8, eps=1e-5)
            bn.weight.copy_(torch.rand(8) + 0.5)
            bn.bias.copy_(torch.randn(8))
            bn.running_mean.copy_(torch.randn(8))
            bn.running_var.copy_(torch.rand(8) + 0.1)
            bn.eval()
            x = torch.randn(2, 6, 11, 9)
            arrays = dict(
                input=x,
                weight=conv.weight,
                gamma=bn.weight,
                beta=bn.bias,
                mean=bn.running_mean,
                var=bn.running_var,
                output=bn(conv(x)),
            )
            if bias:
                arrays["bias"] = conv.bias
            put(key, dict(stride=stride, padding=1, groups=1, eps=bn.eps), **arrays)

        special = torch.tensor(
            [-1e4, -100.0, -88.0, -30.0, -20.5, -20.0, -1e-3, -0.0, 0.0, 1e-3, 0.5, 15.0, 19.99,
             20.0, 20.01, 25.0, 88.0, 100.0, 1e4]
        )
        x = torch.cat([special, torch.randn(200) * 12.0])
        put("act.mixed", {}, input=x, sigmoid=torch.sigmoid(x),
            softplus=torch.nn.functional.softplus(x), relu=torch.relu(x))

        pair_target = [0, 2, 0, 2, 2, 1, 0]
        n_targets = 4  # target 3 has no rows: zeros
        maps = torch.randn(len(pair_target), 3, 4, 5)
        fused = torch.zeros(n_targets, 3, 4, 5)
        for i in range(n_targets):
            rows = [p for p, t in enumerate(pair_target) if t == i]
            if rows:
                fused[i] = torch.relu(maps[rows].amax(dim=0))
        put("pool.fusion", dict(pair_target=pair_target, n_targets=n_targets), maps=maps, output=fused)

        # Wide enough for the direct AVX-512 paths (input width >= 16): the stride-2 3x3 conv
        # with two registers per row (32 outputs) and with a masked tail (19 outputs, two
        # channel blocks), and the same-size depthwise conv with whole 16-lane blocks and a tail.
        conv_case("conv.k3s2p1_wide", 1, 8, 16, 40, 64, 3, 2, 1, 1, True)
        conv_case("conv.k3s2p1_wide_odd", 2, 5, 14, 21, 37, 3, 2, 1, 1, False)
        conv_case("conv.depthwise_wide", 1, 8, 8, 20, 37, 3, 1, 1, 8, True)
        # The Winograd path (3x3, stride 1, >= 8 input channels, even size, width >= 32): a
        # partial block of 16 tiles, two channel blocks, a channel chunk cut short (40 = 16 +
        # 16 + 8), and more than one band of output rows.
        conv_case("conv.winograd", 1, 40, 14, 18, 40, 3, 1, 1, 1, True)
        conv_case("conv.winograd_64", 1, 32, 12, 8, 64, 3, 1, 1, 1, False)
        # The Winograd sub-pixel path of ConvTranspose(4, 2, 1) (>= 16 inputs, >= 32 outputs,
        # even input >= 32 wide): a partial tile block, three channel blocks (32 = 11 + 11 + 10),
        # two channel chunks (40 = 32 + 8), two bands of input rows.
        deconv_case("deconv.winograd", 1, 40, 32, 18, 34, 4, 2, 1, True)
        # The Winograd path at its fewest input channels (8, C_p of Eq. 16): one channel chunk
        # cut short, one channel block, two bands of output rows.
        conv_case("conv.winograd_c8", 1, 8, 8, 20, 64, 3, 1, 1, 1, True)
        # The narrow Winograd path (images 16 or 8 wide, the encoders' BasicBlock convs): 16
        # wide, two tile rows per register, two bands, the last register half outside the
        # image, two channel chunks (24 = 16 + 8) and two channel blocks; 8 wide, four tile
        # rows per register, the last one partial, three images.
        conv_case("conv.winograd_w16", 2, 24, 20, 22, 16, 3, 1, 1, 1, True)
        conv_case("conv.winograd_w8", 3, 16, 13, 10, 8, 3, 1, 1, 1, False)
        # F(4x4, 3x3) (sides multiples of 4, width >= 64; conv.winograd_64 and
        # conv.winograd_c8 take it too): the last register of 16 tiles partial (80 = 64 +
        # 16 columns), two bands of output rows (24 = 16 + 8), three channel chunks (40 = 16 +
        # 16 + 8), two channel blocks, two images.
        conv_case("conv.winograd_f4", 2, 40, 14, 24, 80, 3, 1, 1, 1, True)
        # The stacked direct kernels (outputs 8 or 16 wide, the encoders' stride-2 convs at
        # the smaller sizes; inputs 8 wide, the decoders' first ConvT): 8 outputs wide, two
        # rows a register, an odd row count, two channel blocks, two images; 16 wide, a row a
        # register and two a tile, an odd row count; the sub-pixel kernel on 8-wide inputs
        # with an odd row count, two images.
        conv_case("conv.k3s2p1_w8", 2, 13, 14, 15, 16, 3, 2, 1, 1, True)
        conv_case("conv.k3s2p1_w16", 1, 6, 12, 29, 32, 3, 2, 1, 1, False)
        deconv_case("deconv.k4s2p1_w8", 2, 12, 9, 7, 8, 4, 2, 1, True)
        # The 1x1 stride-2 shortcut on the direct kernel (input width >= 16): 16 outputs wide
        # (a row a register), an odd row count, two channel blocks.
        conv_case("conv.k1s2_wide", 2, 12, 20, 15, 32, 1, 2, 0, 1, True)
        # F(4x4, 3x3) two tile rows per register (32 wide): five tile rows (the last
        # register's second row outside the image), two bands (20 = 16 + 4 rows), one channel
        # chunk (24 < 32; two chunks while the stacked registers took 16 channels a chunk),
        # two channel blocks, two images.
        conv_case("conv.winograd_f4_w32", 2, 24, 14, 20, 32, 3, 1, 1, 1, True)
        # Four tile rows per register (16 wide, from 64 input channels): three tile rows (the
        # last register's fourth row outside the image), two channel chunks of 32 (four of 16
        # when the fixture was made), one channel block, three images.
        conv_case("conv.winograd_f4_w16", 3, 64, 9, 12, 16, 3, 1, 1, 1, False)
        # The stacked registers' chunks of 32 channels with a partial last one (40 = 32 + 8),
        # 32 wide, two channel blocks, two images.
        conv_case("conv.winograd_f4_w32_chunks", 2, 40, 14, 12, 32, 3, 1, 1, 1, True)
        # F(2x2, 3x3) at stride 2 (sides multiples of 4, input width >= 64, >= 16 channels):
        # 64 wide (one register a tile row), two channel chunks (20 = 16 + 4), three channel
        # blocks (26 = 9 + 9 + 8), three bands of input rows (36 = 16 + 16 + 4), two images;
        # 128 wide (two registers a tile row), one chunk, one block.
        conv_case("conv.winograd_s2_w64", 2, 20, 26, 36, 64, 3, 2, 1, 1, True)
        conv_case("conv.winograd_s2_w128", 1, 16, 12, 20, 128, 3, 2, 1, 1, False)
        # Two tile rows a register (32 wide, from 64 channels): five tile rows (the last
        # register's second row outside the image), five chunks (72 = 4 x 16 + 8), two
        # channel blocks, three images.
        conv_case("conv.winograd_s2_w32", 3, 72, 14, 20, 32, 3, 2, 1, 1, True)
        # The BasicBlock's conv1 (3x3, stride 2, ReLU) and its 1x1 stride-2 shortcut on one
        # input, the shortcut computed from the stride-2 Winograd form's input transform: 64
        # wide with two channel chunks and two blocks of the shortcut (20 = 10 + 10), and 32
        # wide (two tile rows a register), the shortcut without a bias.
        for key, (n, cin, cout, h, w, sc_bias) in {
            "shortcut.s2_w64": (2, 24, 20, 20, 64, True),
            "shortcut.s2_w32": (1, 64, 12, 24, 32, False),
        }.items():
            conv1 = torch.nn.Conv2d(cin, cout, 3, 2, 1, bias=True)
            sc = torch.nn.Conv2d(cin, cout, 1, 2, 0, bias=sc_bias)
            x = torch.randn(n, cin, h, w)
            arrays = dict(input=x, weight=conv1.weight, bias=conv1.bias,
                          output=torch.relu(conv1(x)), shortcut_weight=sc.weight,
                          shortcut_output=sc(x))
            if sc_bias:
                arrays["shortcut_bias"] = sc.bias
            put(key, {}, **arrays)
        # The Winograd sub-pixel path on inputs 16 or 8 wide (the decoders' first ConvT, 16
        # outputs): 16 wide, two tile rows a register, five tile rows (the last register's
        # second row outside the image), two channel chunks (40 = 32 + 8), two channel
        # blocks, two images; 8 wide, four tile rows a register, six tile rows (the last
        # register half outside), one block of 20, three images.
        deconv_case("deconv.winograd_w16", 2, 40, 16, 10, 16, 4, 2, 1, True)
        deconv_case("deconv.winograd_w8", 3, 24, 20, 12, 8, 4, 2, 1, False)

    OUT.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(OUT), metadata=meta)
    print(f"wrote {OUT} ({OUT.stat().st_size} bytes, {len(tensors)} tensors)")


if __name__ == "__main__":
    main()
