//! Data-parallel Adam: two ranks of batch B take the step one process
//! takes on batch 2B.

use std::sync::Arc;

use expo_algos::adam::Adam;
use tch::nn::{self, Module, VarStore};
use tch::{Device, Kind, Tensor};

/// Fixed numbers (not libtorch's generator, which other tests share).
fn fixed(n: i64, shape: &[i64], phase: f64) -> Tensor {
    (Tensor::arange(n, (Kind::Float, Device::Cpu)) * 0.37 + phase)
        .sin()
        .view(shape)
}

/// A linear model from fixed weights, three Adam steps of the mean squared
/// error on rows `rows` of a fixed batch of 8; with `group`, gradients
/// averaged over its ranks. Returns the weights and bias after the steps,
/// and the gradients the first step applied.
fn train(
    rows: std::ops::Range<i64>,
    group: Option<Arc<expo_dist::ProcessGroup>>,
) -> (Vec<f32>, Vec<f32>) {
    let vs = VarStore::new(Device::Cpu);
    let mut lin = nn::linear(vs.root() / "l", 4, 3, Default::default());
    tch::no_grad(|| {
        lin.ws.copy_(&fixed(12, &[3, 4], 0.1));
        if let Some(b) = lin.bs.as_mut() {
            b.copy_(&fixed(3, &[3], 0.7));
        }
    });
    let x = fixed(32, &[8, 4], 0.3).narrow(0, rows.start, rows.end - rows.start);
    let y = fixed(24, &[8, 3], 1.1).narrow(0, rows.start, rows.end - rows.start);
    let mut opt = Adam::new(&vs, 1e-2);
    opt.set_sync(group);
    let flat = |a: &Tensor, b: &Tensor| {
        let mut v = Vec::<f32>::try_from(a.flatten(0, -1)).unwrap();
        v.extend(Vec::<f32>::try_from(b).unwrap());
        v
    };
    let mut first_grads = Vec::new();
    for i in 0..3 {
        let loss = (lin.forward(&x) - &y).square().mean(Kind::Float);
        opt.backward_step(&loss).unwrap();
        if i == 0 {
            // What the step applied: the all-reduce works in place.
            first_grads = flat(&lin.ws.grad(), &lin.bs.as_ref().unwrap().grad());
        }
    }
    (flat(&lin.ws, lin.bs.as_ref().unwrap()), first_grads)
}

#[test]
fn two_ranks_of_batch_four_step_as_one_process_of_batch_eight() {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let ranks: Vec<(Vec<f32>, Vec<f32>)> = std::thread::scope(|s| {
        let h: Vec<_> = (0..2)
            .map(|rank| {
                s.spawn(move || {
                    let r = expo_dist::Rendezvous {
                        addr: "127.0.0.1".into(),
                        port,
                        rank,
                        world: 2,
                    };
                    let g = expo_dist::ProcessGroup::new(&r, std::time::Duration::from_secs(30))
                        .unwrap();
                    let rows = rank as i64 * 4..rank as i64 * 4 + 4;
                    train(rows, Some(Arc::new(g)))
                })
            })
            .collect();
        h.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let (whole, whole_grads) = train(0..8, None);
    let (_, half_grads) = train(0..4, None);
    let close = |a: &[f32], b: &[f32], tol: f32| {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < tol)
    };
    for (weights, grads) in &ranks {
        assert!(
            close(grads, &whole_grads, 1e-6),
            "{grads:?} against batch 8 {whole_grads:?}"
        );
        assert!(
            close(weights, &whole, 1e-6),
            "{weights:?} against batch 8 {whole:?}"
        );
    }
    // The check can fail: rank 0's half alone has other gradients.
    assert!(!close(&half_grads, &whole_grads, 1e-3), "{half_grads:?}");
}
