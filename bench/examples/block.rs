use candle_core::{Device, Tensor, D, Module};
use std::time::Instant;
fn main() -> anyhow::Result<()> {
    let d = Device::Cpu;
    let (b, t, dm, h) = (64usize, 39usize, 96usize, 4usize);
    let x = Tensor::randn(0f32, 1., (b, t, dm), &d)?;
    let w = Tensor::randn(0f32, 0.02, (dm, 3 * dm), &d)?;
    let bias = Tensor::zeros(3 * dm, candle_core::DType::F32, &d)?;
    let lw = Tensor::ones(dm, candle_core::DType::F32, &d)?; let lb = Tensor::zeros(dm, candle_core::DType::F32, &d)?;
    for _ in 0..3 {
        let mut tm = vec![];
        let mut s = Instant::now();
        let mut lap = |name: &'static str, s: &mut Instant| { tm.push((name, s.elapsed().as_secs_f64()*1e3)); *s = Instant::now(); };
        let ln = coin_modules::fused::layer_norm(&x, &lw, &lb, 1e-5)?; lap("ln", &mut s);
        let r = ln.reshape((b * t, dm))?; lap("reshape", &mut s);
        let m = r.matmul(&w)?; lap("matmul qkv", &mut s);
        let qkv = coin_modules::fused::add_bias(&m, &bias)?.reshape((b, t, 3 * dm))?; lap("bias", &mut s);
        let dh = dm / h;
        let split = |k: usize| qkv.narrow(D::Minus1, k * dm, dm).unwrap().reshape((b, t, h, dh)).unwrap().transpose(1, 2).unwrap().contiguous().unwrap();
        let (q, k, v) = (split(0), split(1), split(2)); lap("split heads", &mut s);
        let kt = k.t()?; lap("k.t", &mut s);
        let sc = q.matmul(&kt)?; lap("q@kT", &mut s);
        let att = coin_modules::fused::attention_softmax(&sc, 0.2, true)?; lap("softmax", &mut s);
        let y = att.matmul(&v)?; lap("att@v", &mut s);
        let y = y.transpose(1, 2)?.reshape((b, t, dm))?; lap("merge heads", &mut s);
        let g = coin_modules::fused::gelu(&Tensor::randn(0f32, 1., (b*t, 4*dm), &d)?)?; lap("randn+gelu", &mut s);
        let _ = (y, g);
        println!("{:?}", tm.iter().map(|(n, v)| format!("{n} {v:.2}")).collect::<Vec<_>>());
    }
    let _ = Module::forward(&candle_nn::Linear::new(w.t()?, None), &x.reshape((b*t, dm))?)?;
    Ok(())
}
