//! The SAC baselines' losses (HIL-SERL's RLPD, DSRL's noise aliasing) on
//! small tensors with hand-checked values.

use expo_algos::sac::{actor_loss, critic_loss, distill_loss, sac_target, SacConfig};
use tch::Tensor;

fn t(v: &[f32]) -> Tensor {
    Tensor::from_slice(v)
}

fn close(got: f64, want: f64) {
    assert!((got - want).abs() < 1e-5, "got {got}, want {want}");
}

#[test]
fn the_backup_takes_the_pairs_minimum_and_no_entropy_unless_asked() {
    // Two target members, three rows; gamma^k = 0.9, the last row done.
    let next_q = t(&[2.0, 5.0, 1.0, /* */ 3.0, 4.0, 7.0]).view([2, 3]);
    let log_prob = t(&[-1.0, 2.0, 0.5]);
    let (reward, discount, done) = (t(&[1.0, 0.0, 0.5]), t(&[0.9; 3]), t(&[0.0, 0.0, 1.0]));
    let y = sac_target(&reward, &discount, &done, &next_q, &log_prob, 0.1, false);
    // Minima (2, 4, 1): 1 + 0.9 * 2, 0 + 0.9 * 4, and 0.5 (done: no bootstrap).
    let y = Vec::<f32>::try_from(&y).unwrap();
    for (g, w) in y.iter().zip([2.8, 3.6, 0.5]) {
        close(f64::from(*g), w);
    }
    // SAC's soft backup subtracts alpha log pi from the minimum.
    let soft = sac_target(&reward, &discount, &done, &next_q, &log_prob, 0.1, true);
    let soft = Vec::<f32>::try_from(&soft).unwrap();
    for (g, w) in soft
        .iter()
        .zip([1.0 + 0.9 * (2.0 + 0.1), 0.9 * (4.0 - 0.2), 0.5])
    {
        close(f64::from(*g), w);
    }
}

#[test]
fn the_critic_loss_averages_every_members_squared_error() {
    // q [2, 2], y [2]: errors (1, -2) and (0, 3) -> (1 + 4 + 0 + 9) / 4.
    let q = t(&[2.0, 0.0, 1.0, 5.0]).view([2, 2]);
    let y = t(&[1.0, 2.0]);
    close(critic_loss(&q, &y).double_value(&[]), 3.5);
}

#[test]
fn the_actor_loss_is_alpha_log_pi_less_the_members_mean() {
    // Three members, two rows: means (2, -1); alpha 0.5, log pi (-2, 4).
    let q = t(&[1.0, 0.0, /* */ 2.0, -1.0, /* */ 3.0, -2.0]).view([3, 2]);
    let log_prob = t(&[-2.0, 4.0]);
    let alpha = Tensor::from(0.5f32);
    // Rows: 0.5 * -2 - 2 = -3 and 0.5 * 4 + 1 = 3; the mean is 0.
    close(actor_loss(&q, &log_prob, &alpha).double_value(&[]), 0.0);
    let alpha = Tensor::from(0.1f32);
    // Rows: -0.2 - 2 and 0.4 + 1: mean -0.4.
    close(actor_loss(&q, &log_prob, &alpha).double_value(&[]), -0.4);
}

#[test]
fn the_noise_critic_regresses_member_by_member() {
    // Q^W and Q^A [2 members, 2 rows]: differences (1, 0) and (-1, 2).
    let noise_q = t(&[1.0, 2.0, 0.0, 4.0]).view([2, 2]);
    let action_q = t(&[0.0, 2.0, 1.0, 2.0]).view([2, 2]);
    close(distill_loss(&noise_q, &action_q).double_value(&[]), 1.5);
    // Against the members' mean instead it would be (0.5^2 + 0 + 0.5^2 + 2^2) / 4.
    let mean = action_q
        .mean_dim(0, true, tch::Kind::Float)
        .expand([2, 2], false);
    close(distill_loss(&noise_q, &mean).double_value(&[]), 1.125);
}

#[test]
fn the_entropy_target_is_minus_half_the_actor_outputs_unless_set() {
    let sac = SacConfig::default();
    assert_eq!(sac.target_entropy_for(40), -20.0);
    let set = SacConfig {
        target_entropy: Some(-3.0),
        ..SacConfig::default()
    };
    assert_eq!(set.target_entropy_for(40), -3.0);
    assert_eq!(
        (sac.utd, sac.initial_alpha, sac.backup_entropy),
        (10, 0.1, false),
        "the paper's appendix"
    );
}
