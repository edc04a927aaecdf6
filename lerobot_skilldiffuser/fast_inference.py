"""A planner copy for sampling: its 1D convolutions run as matrix products, optionally in bfloat16.

The temporal U-Net convolves over a planning horizon of a few steps (8 at the paper's size, 2 at
its deepest level) with up to 1024 channels. At such lengths a convolution is a matrix-vector
product bound by reading its weights, and torch's CPU convolution (oneDNN) is slow at it: a
1024-channel, kernel-5 layer at length 2 took 2.16 ms against 0.81 ms as one `addmm` over the
unfolded windows (0.49 ms in bfloat16), 2 threads, batch 2; `torch.compile` did not help (68 -> 67
ms per U-Net forward, after a 63 s compile). Those two were one-off measurements with unshipped
scripts; `benchmarks/bench_policy.py` measures the whole plan both ways. Hence this small rewrite. It computes the same sums as `nn.Conv1d`; kernel taps
that only ever meet the zero padding (at lengths shorter than the kernel) are left out.
"""

import copy

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn


def native_cpu_bfloat16() -> bool:
    """Whether this CPU multiplies bfloat16 natively (AVX512-BF16 or AMX); emulated bfloat16 is slower
    than float32. torch has no public query for it (`get_cpu_capability` says "AVX512" either way)."""
    return torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()


def resolve_precision(precision: str, device: torch.device) -> torch.dtype:
    """`inference_precision` -> the dtype of the planner's matrix products on `device`.

    "auto" is bfloat16 on a CPU with native bfloat16 and float32 elsewhere (untimed on GPUs).
    """
    if precision == "auto":
        return torch.bfloat16 if device.type == "cpu" and native_cpu_bfloat16() else torch.float32
    return {"float32": torch.float32, "bfloat16": torch.bfloat16}[precision]


class GemmConv1d(nn.Module):
    """`nn.Conv1d` (zero padding, no groups or dilation) as one matrix product over unfolded windows.

    Weights are kept as (out_channels, in_channels * kernel) in `dtype`; inputs are cast to it and
    outputs cast back. Per input length, the kernel taps that never reach an input frame are cut.
    """

    def __init__(self, conv: nn.Conv1d, dtype: torch.dtype):
        super().__init__()
        if conv.groups != 1 or conv.dilation != (1,) or conv.padding_mode != "zeros" or isinstance(conv.padding, str):
            raise ValueError(f"GemmConv1d supports plain zero-padded convolutions only, not {conv}.")
        self.stride, self.padding = conv.stride[0], conv.padding[0]
        self.kernel_size = conv.kernel_size[0]
        self.weight = nn.Parameter(conv.weight.detach().to(dtype), requires_grad=False)  # (O, I, K)
        bias = conv.bias.detach() if conv.bias is not None else torch.zeros(conv.out_channels)
        self.bias = nn.Parameter(bias.to(dtype), requires_grad=False)  # (O,)
        self._matrices: dict[int, tuple[Tensor, int, int]] = {}

    def _matrix(self, length: int) -> tuple[Tensor, int, int]:
        """(O, I * k) weights of the taps that meet an input of `length`, their count k and left padding."""
        if length not in self._matrices:
            out_length = (length + 2 * self.padding - self.kernel_size) // self.stride + 1
            # Tap j reads input frame h * stride + j - padding for output frames h = 0 .. out_length - 1.
            first = max(0, self.padding - (out_length - 1) * self.stride)
            last = min(self.kernel_size - 1, length - 1 + self.padding)
            taps = self.weight[:, :, first : last + 1]  # (O, I, k)
            self._matrices[length] = (taps.reshape(taps.shape[0], -1), last - first + 1, self.padding - first)
        return self._matrices[length]

    def forward(self, x: Tensor) -> Tensor:
        """x (B, I, L) -> (B, O, L_out)."""
        batch, _, length = x.shape
        matrix, taps, left = self._matrix(length)
        out_length = (length + 2 * self.padding - self.kernel_size) // self.stride + 1
        right = (out_length - 1) * self.stride + taps - left - length
        windows = F.pad(x, (left, max(right, 0)))[..., : left + length + right]  # (B, I, L')
        windows = windows.unfold(2, taps, self.stride)  # (B, I, L_out, k)
        windows = windows.permute(0, 2, 1, 3).reshape(batch * out_length, -1).to(matrix.dtype)
        out = torch.addmm(self.bias, windows, matrix.t())  # (B * L_out, O)
        return out.reshape(batch, out_length, -1).transpose(1, 2).to(x.dtype)


def gemm_planner(planner: nn.Module, dtype: torch.dtype) -> nn.Module:
    """A frozen copy of `planner` whose `nn.Conv1d` layers are `GemmConv1d` in `dtype`."""
    fast = copy.deepcopy(planner).requires_grad_(False).eval()
    for module in list(fast.modules()):
        for child_name, child in module.named_children():
            if type(child) is nn.Conv1d:
                setattr(module, child_name, GemmConv1d(child, dtype))
    return fast
