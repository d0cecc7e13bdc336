//! Small layers shared by the modules, written so that every parameter gets its gradient
//! (candle's `LayerNorm::forward`, `ops::layer_norm` and `ops::softmax_last_dim` drop them).

use candle_core::{Module, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::error::Result;

/// `y = x W + b` with `W` stored `[in, out]`, as Hugging Face's GPT-2 `Conv1D` stores it.
#[derive(Debug, Clone)]
pub struct Dense {
    pub weight: Tensor,
    pub bias: Tensor,
}

impl Dense {
    /// GPT-2's initialisation: weights N(0, `std`) (zeros at `std` 0), biases 0.
    pub fn new(vb: VarBuilder, input: usize, output: usize, std: f64) -> Result<Dense> {
        let init = if std == 0.0 { Init::Const(0.0) } else { Init::Randn { mean: 0.0, stdev: std } };
        let weight = vb.get_with_hints((input, output), "weight", init)?;
        let bias = vb.get_with_hints(output, "bias", Init::Const(0.0))?;
        Ok(Dense { weight, bias })
    }

    /// PyTorch's `nn.Linear` initialisation (uniform ±1/√in), for layers followed by ReLU.
    pub fn kaiming(vb: VarBuilder, input: usize, output: usize) -> Result<Dense> {
        let bound = 1.0 / (input as f64).sqrt();
        let weight = vb.get_with_hints((input, output), "weight", Init::Uniform { lo: -bound, up: bound })?;
        let bias = vb.get_with_hints(output, "bias", Init::Uniform { lo: -bound, up: bound })?;
        Ok(Dense { weight, bias })
    }
}

impl Module for Dense {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        crate::fused::linear(xs, &self.weight, &self.bias)
    }
}

impl Dense {
    /// `relu(x W + b)` in one fused operation.
    pub fn forward_relu(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        crate::fused::linear_relu(xs, &self.weight, &self.bias)
    }
}

/// The auxiliary decoders' shape: each row's input flattened, one hidden ReLU layer, a linear
/// output (weights `fc1`, `out`).
#[derive(Debug, Clone)]
pub struct Probe {
    hidden: Dense,
    out: Dense,
}

impl Probe {
    pub fn new(vb: VarBuilder, input: usize, hidden: usize, output: usize) -> Result<Probe> {
        Ok(Probe { hidden: Dense::kaiming(vb.pp("fc1"), input, hidden)?, out: Dense::kaiming(vb.pp("out"), hidden, output)? })
    }

    /// `[n, ...]` to `[n, output]`.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.out.forward(&self.hidden.forward_relu(&x.flatten_from(1)?)?)
    }
}

/// Layer normalisation over the last dimension (the fused operation; [`LayerNorm::composed`]
/// is the same from candle's operations, for checking it).
#[derive(Debug, Clone)]
pub struct LayerNorm {
    pub weight: Tensor,
    pub bias: Tensor,
    pub eps: f64,
}

impl LayerNorm {
    pub fn new(vb: VarBuilder, size: usize, eps: f64) -> Result<LayerNorm> {
        Ok(LayerNorm { weight: vb.get_with_hints(size, "weight", Init::Const(1.0))?, bias: vb.get_with_hints(size, "bias", Init::Const(0.0))?, eps })
    }
}

impl Module for LayerNorm {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        crate::fused::layer_norm(xs, &self.weight, &self.bias, self.eps)
    }
}

impl LayerNorm {
    pub fn composed(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        crate::fused::layer_norm_composed(xs, &self.weight, &self.bias, self.eps)
    }
}

/// Softmax along `dim`, from differentiable operations; the maximum is subtracted without a
/// gradient of its own (it cancels out).
pub fn softmax(xs: &Tensor, dim: usize) -> candle_core::Result<Tensor> {
    let max = xs.max_keepdim(dim)?.detach();
    let e = xs.broadcast_sub(&max)?.exp()?;
    e.broadcast_div(&e.sum_keepdim(dim)?)
}

/// A 0/1 mask `[n, t]` as a tensor, 1 where a position holds something.
pub fn mask_tensor(mask: &[f32], n: usize, t: usize, device: &candle_core::Device) -> Result<Tensor> {
    Ok(Tensor::from_slice(mask, (n, t), device)?)
}

/// A convolution over channels-last input (`[n, t, c]` or `[n, h, w, c]`) as one matrix
/// product: the input's windows are laid side by side (unfolded), then multiplied by the
/// kernel stored `[k · c_in, c_out]` (kernel offset major). candle's own convolutions take
/// channels-first input and their backward on the CPU is slow; this is one copy and one GEMM
/// each way.
#[derive(Debug, Clone)]
pub struct Conv {
    dense: Dense,
    kernel: usize,
    stride: usize,
    /// Zeros before and after along each spatial dimension.
    pad: (usize, usize),
}

impl Conv {
    /// `spatial` is 1 or 2; weights as PyTorch initialises convolutions (uniform ±1/√fan-in).
    pub fn new(vb: VarBuilder, spatial: usize, input: usize, output: usize, kernel: usize, stride: usize, pad: (usize, usize)) -> Result<Conv> {
        let dense = Dense::kaiming(vb, kernel.pow(spatial as u32) * input, output)?;
        Ok(Conv { dense, kernel, stride, pad })
    }

    /// `[n, t, c]` → `[n, t_out, c_out]`, stride 1.
    pub fn forward_1d(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.run_1d(x, false)
    }

    /// The same followed by a ReLU (fused into the matrix product).
    pub fn forward_1d_relu(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.run_1d(x, true)
    }

    /// `[n, h, w, c]` → `[n, h_out, w_out, c_out]`.
    pub fn forward_2d(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.run_2d(x, false)
    }

    /// The same followed by a ReLU (fused into the matrix product).
    pub fn forward_2d_relu(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.run_2d(x, true)
    }

    /// The convolution of input already laid out as its windows, `[n, h_out, w_out, k · k ·
    /// c_in]` (offsets major, channels minor, as [`crate::fused::unfold`] lays them), on any
    /// device.
    pub fn forward_windows(&self, windows: &Tensor, relu: bool) -> candle_core::Result<Tensor> {
        self.dense(windows, relu)
    }

    fn dense(&self, cols: &Tensor, relu: bool) -> candle_core::Result<Tensor> {
        if relu { self.dense.forward_relu(cols) } else { self.dense.forward(cols) }
    }

    fn run_1d(&self, x: &Tensor, relu: bool) -> candle_core::Result<Tensor> {
        let (n, t, c) = x.dims3()?;
        if !x.device().is_cpu() {
            let y = self.candle_conv(&x.reshape((n, 1, t, c))?, (0, 0))?.squeeze(1)?;
            return if relu { y.relu() } else { Ok(y) };
        }
        if self.kernel == 1 && self.pad == (0, 0) {
            return self.dense(x, relu);
        }
        let cols = crate::fused::unfold(&x.reshape((n, 1, t, c))?, 1, self.kernel, 1, (0, 0), self.pad)?;
        let (_, _, t_out, width) = cols.dims4()?;
        self.dense(&cols.reshape((n, t_out, width))?, relu)
    }

    fn run_2d(&self, x: &Tensor, relu: bool) -> candle_core::Result<Tensor> {
        let k = self.kernel;
        // A pointwise convolution is its matrix product: no windows to lay out.
        if k == 1 && self.stride == 1 && self.pad == (0, 0) {
            return self.dense(x, relu);
        }
        if !x.device().is_cpu() {
            let y = self.candle_conv(x, self.pad)?;
            return if relu { y.relu() } else { Ok(y) };
        }
        self.dense(&crate::fused::unfold(x, k, k, self.stride, self.pad, self.pad)?, relu)
    }

    /// The same through candle's channels-first convolution (for devices without the fused
    /// unfold): the kernel `[kh · kw · c_in, c_out]` viewed as `[c_out, c_in, kh, kw]`.
    fn candle_conv(&self, x: &Tensor, pad_h: (usize, usize)) -> candle_core::Result<Tensor> {
        let (_, h, _, c) = x.dims4()?;
        let out = self.dense.weight.dim(1)?;
        let kh = if h == 1 && pad_h == (0, 0) { 1 } else { self.kernel };
        let w = self.dense.weight.reshape((kh, self.kernel, c, out))?.permute((3, 2, 0, 1))?.contiguous()?;
        let xp = x.pad_with_zeros(1, pad_h.0, pad_h.1)?.pad_with_zeros(2, self.pad.0, self.pad.1)?;
        let y = xp.permute((0, 3, 1, 2))?.contiguous()?.conv2d(&w, 0, self.stride, 1, 1)?;
        let y = y.broadcast_add(&self.dense.bias.reshape((1, out, 1, 1))?)?;
        y.permute((0, 2, 3, 1))?.contiguous()
    }
}
