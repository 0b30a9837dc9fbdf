//! Probe: the default encoder's convolutions (batch 64) in float32 against
//! bfloat16, forward + backward, one libtorch thread.
//! `cargo run -p expo-nets --example conv_bf16`
use std::time::Instant;
use tch::{Device, Kind, Tensor};

fn main() {
    tch::set_num_threads(1);
    for &(c_in, c_out, hw, stride) in &[
        (3i64, 16i64, 64i64, 2i64),
        (16, 16, 32, 1),
        (16, 32, 32, 2),
        (32, 32, 16, 1),
    ] {
        for kind in [Kind::Float, Kind::BFloat16] {
            let x = Tensor::randn([64, c_in, hw, hw], (Kind::Float, Device::Cpu))
                .set_requires_grad(true);
            let w = Tensor::randn([c_out, c_in, 3, 3], (Kind::Float, Device::Cpu))
                .set_requires_grad(true);
            let run = || {
                let y = x
                    .to_kind(kind)
                    .conv2d(
                        &w.to_kind(kind),
                        None::<Tensor>,
                        [stride, stride],
                        [1, 1],
                        [1, 1],
                        1,
                    )
                    .to_kind(Kind::Float);
                y.sum(Kind::Float).backward();
            };
            for _ in 0..3 {
                run();
            }
            let t = Instant::now();
            for _ in 0..10 {
                run();
            }
            println!(
                "{c_in}->{c_out} {hw}x{hw} s{stride} {kind:?}: {:.2} ms fwd+bwd",
                t.elapsed().as_secs_f64() * 100.0
            );
        }
    }
}
