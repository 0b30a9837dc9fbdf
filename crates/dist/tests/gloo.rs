//! Gloo process groups of two ranks on loopback, one thread per rank.

use std::time::{Duration, Instant};

use expo_dist::{ProcessGroup, Rendezvous};
use tch::{Device, Kind, Tensor};

/// A port nobody listens on now.
fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap().port()
}

fn rdv(port: u16, rank: usize, world: usize) -> Rendezvous {
    Rendezvous {
        addr: "127.0.0.1".into(),
        port,
        rank,
        world,
    }
}

/// Runs `f(group)` on `world` threads, one rank each; returns their results
/// by rank.
fn on_ranks<T: Send>(
    world: usize,
    timeout: Duration,
    f: impl Fn(ProcessGroup) -> T + Sync,
) -> Vec<T> {
    let port = free_port();
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..world)
            .map(|rank| {
                let f = &f;
                s.spawn(move || f(ProcessGroup::new(&rdv(port, rank, world), timeout).unwrap()))
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    })
}

#[test]
fn all_reduce_mean_gives_every_rank_the_mean_of_each_tensor_of_each_kind() {
    assert!(expo_dist::has_gloo(), "built without Gloo's headers");
    let got = on_ranks(2, Duration::from_secs(20), |g| {
        let r = g.rank() as f64;
        let a = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0]).view([2, 2]) * (r + 1.0);
        let b = Tensor::full([3], 10.0 * r, (Kind::Double, Device::Cpu));
        let c = Tensor::from_slice(&[r as f32 - 5.0]);
        g.all_reduce_mean(&[a.shallow_clone(), b.shallow_clone(), c.shallow_clone()])
            .unwrap();
        (
            Vec::<f32>::try_from(a.flatten(0, -1)).unwrap(),
            Vec::<f64>::try_from(b).unwrap(),
            Vec::<f32>::try_from(c).unwrap(),
            a.size(),
        )
    });
    for (a, b, c, shape) in got {
        // Means of (1,2,3,4) x 1 and x 2; of 0 and 10; of -5 and -4.
        assert_eq!(a, vec![1.5, 3.0, 4.5, 6.0]);
        assert_eq!(b, vec![5.0; 3]);
        assert_eq!(c, vec![-4.5]);
        assert_eq!(shape, vec![2, 2], "shapes are kept");
    }
}

#[test]
fn broadcast_copies_the_roots_tensors_to_every_rank() {
    let got = on_ranks(2, Duration::from_secs(20), |g| {
        let t = Tensor::from_slice(&[g.rank() as f32 + 7.0; 4]);
        g.broadcast(&[t.shallow_clone()], 1).unwrap();
        let err = g
            .broadcast(&[t.shallow_clone()], 2)
            .unwrap_err()
            .to_string();
        g.barrier().unwrap();
        (Vec::<f32>::try_from(t).unwrap(), err)
    });
    for (t, err) in got {
        assert_eq!(t, vec![8.0; 4]);
        assert!(err.contains("expected a rank below 2"), "{err}");
    }
}

const CHILD_PORT: &str = "EXPO_DIST_TEST_RANK1_PORT";

#[test]
fn a_rank_killed_mid_run_makes_the_others_next_collective_fail_not_hang() {
    let timeout = Duration::from_secs(5);
    let one = || Tensor::ones([8], (Kind::Float, Device::Cpu));
    if let Ok(port) = std::env::var(CHILD_PORT) {
        // Rank 1, this test binary run again by the test below: one
        // collective in step with rank 0, then wait to be killed.
        let g = ProcessGroup::new(&rdv(port.parse().unwrap(), 1, 2), timeout).unwrap();
        g.all_reduce_mean(&[one()]).unwrap();
        std::thread::sleep(Duration::from_secs(120));
        return;
    }
    let port = free_port();
    let mut child = std::process::Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "a_rank_killed_mid_run_makes_the_others_next_collective_fail_not_hang",
            "--test-threads",
            "1",
        ])
        .env(CHILD_PORT, port.to_string())
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let g = ProcessGroup::new(&rdv(port, 0, 2), timeout).unwrap();
    let t = one();
    g.all_reduce_mean(&[t.shallow_clone()]).unwrap();
    assert_eq!(Vec::<f32>::try_from(&t).unwrap(), vec![1.0; 8]);
    child.kill().unwrap(); // SIGKILL: no goodbye on its sockets
    child.wait().unwrap();
    let start = Instant::now();
    let err = g.all_reduce_mean(&[one()]).unwrap_err().to_string();
    assert!(err.contains("all-reduce on rank 0 of 2"), "{err}");
    // Bounded by the group's timeout (plus slack for a loaded machine).
    assert!(
        start.elapsed() < Duration::from_secs(60),
        "{:?}",
        start.elapsed()
    );
}

#[test]
fn a_group_whose_peers_never_come_fails_to_form_with_the_rendezvous_named() {
    let port = free_port();
    let err = ProcessGroup::new(&rdv(port, 0, 2), Duration::from_secs(2))
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("joining the process group"), "{err}");
    assert!(err.contains(&format!("127.0.0.1:{port}")), "{err}");
}

#[test]
fn torchruns_variables_are_read_and_bad_ones_named() {
    let vars = |pairs: &'static [(&'static str, &'static str)]| {
        move |k: &str| {
            pairs
                .iter()
                .find(|(n, _)| *n == k)
                .map(|(_, v)| v.to_string())
        }
    };
    assert_eq!(Rendezvous::from_vars(vars(&[])).unwrap(), None);
    let r = Rendezvous::from_vars(vars(&[
        ("WORLD_SIZE", "4"),
        ("RANK", "3"),
        ("MASTER_ADDR", "10.0.0.2"),
        ("MASTER_PORT", "29500"),
    ]))
    .unwrap()
    .unwrap();
    assert_eq!(
        r,
        Rendezvous {
            addr: "10.0.0.2".into(),
            port: 29500,
            rank: 3,
            world: 4
        }
    );
    for (bad, words) in [
        (
            &[("WORLD_SIZE", "2"), ("MASTER_PORT", "1")][..],
            "RANK is not",
        ),
        (
            &[("WORLD_SIZE", "2"), ("RANK", "2"), ("MASTER_PORT", "1")][..],
            "RANK < WORLD_SIZE",
        ),
        (
            &[("WORLD_SIZE", "two"), ("RANK", "0"), ("MASTER_PORT", "1")][..],
            "whole number",
        ),
        (
            &[("WORLD_SIZE", "2"), ("RANK", "0"), ("MASTER_PORT", "70000")][..],
            "1..65535",
        ),
        (
            &[
                ("WORLD_SIZE", "2"),
                ("RANK", "0"),
                ("MASTER_PORT", "29500"),
                ("TORCHELASTIC_USE_AGENT_STORE", "True"),
            ][..],
            "launched by torchrun",
        ),
    ] {
        let owned: Vec<(String, String)> = bad
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        let err =
            Rendezvous::from_vars(|k| owned.iter().find(|(n, _)| n == k).map(|(_, v)| v.clone()))
                .unwrap_err()
                .to_string();
        assert!(err.contains(words), "{bad:?}: {err}");
    }
}

/// Joining a group turns libtorch's flight recorder off (its status map is
/// written outside its lock: two groups in one process, like these tests'
/// ranks, crashed in it), where the variable was not set already.
#[test]
fn joining_a_group_turns_the_flight_recorder_off() {
    on_ranks(2, Duration::from_secs(20), |g| g.barrier().unwrap());
    assert_eq!(
        std::env::var("TORCH_FR_BUFFER_SIZE").as_deref(),
        Ok("0"),
        "the flight recorder is still on"
    );
}
