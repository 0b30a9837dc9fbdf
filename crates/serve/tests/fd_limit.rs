//! Out of file descriptors, the accept loop backs off instead of spinning,
//! and serves again once descriptors are free. One test in its own binary:
//! it lowers the whole process's descriptor limit.

mod common;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::tiny;
use expo_learner::Trainer;
use expo_serve::{fingerprint, ActorOptions, RemoteLink, ServeOptions, Server};

fn cpu_seconds() -> f64 {
    let mut u = std::mem::MaybeUninit::<libc::rusage>::zeroed();
    // SAFETY: getrusage fills the struct it is given.
    let u = unsafe {
        libc::getrusage(libc::RUSAGE_SELF, u.as_mut_ptr());
        u.assume_init()
    };
    let t = |v: libc::timeval| v.tv_sec as f64 + v.tv_usec as f64 * 1e-6;
    t(u.ru_utime) + t(u.ru_stime)
}

fn open_fds() -> libc::rlim_t {
    std::fs::read_dir("/proc/self/fd").unwrap().count() as libc::rlim_t
}

fn set_soft_limit(n: libc::rlim_t) {
    let mut r = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: plain rlimit calls on a struct we own.
    unsafe {
        assert_eq!(libc::getrlimit(libc::RLIMIT_NOFILE, &mut r), 0);
        r.rlim_cur = n;
        assert_eq!(libc::setrlimit(libc::RLIMIT_NOFILE, &r), 0);
    }
}

#[test]
fn out_of_descriptors_the_server_backs_off_and_then_serves_again() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(10_000);
    let trainer = Trainer::open(cfg.clone(), dir.path(), true, false).unwrap();
    let mut opts = ServeOptions::loopback(0);
    opts.dead_after = Duration::from_secs(2);
    let server = Server::bind(trainer, opts).unwrap();
    let handle = server.handle().unwrap();
    let addr = handle.addr;
    let thread = std::thread::spawn(move || server.run());
    std::thread::sleep(Duration::from_millis(300));

    // Peers in other processes connect once the limit is down.
    let peers: Vec<_> = (0..4)
        .map(|_| {
            Command::new("bash")
                .arg("-c")
                .arg(format!(
                    "sleep 0.5; exec 3<>/dev/tcp/127.0.0.1/{}; sleep 4",
                    addr.port()
                ))
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .unwrap()
        })
        .collect();
    let limit = {
        let mut r = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        // SAFETY: reads the current limit into a struct we own.
        unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut r) };
        r.rlim_cur
    };
    set_soft_limit(open_fds() + 1);
    let cpu0 = cpu_seconds();
    let t0 = Instant::now();
    std::thread::sleep(Duration::from_millis(2500));
    let busy = (cpu_seconds() - cpu0) / t0.elapsed().as_secs_f64();
    println!(
        "busy while out of descriptors: {:.1}% of a core",
        busy * 100.0
    );
    set_soft_limit(limit);
    assert!(
        busy < 0.3,
        "the process used {:.0}% of a core while out of descriptors",
        busy * 100.0
    );
    // Descriptors free again: an actor is served.
    let opts = ActorOptions::new(
        &format!("ws://{addr}"),
        "after",
        &fingerprint(&cfg),
        cfg.agent.replan,
    );
    let link = RemoteLink::connect(opts, 0);
    assert!(link.is_ok(), "not served after recovery: {:?}", link.err());
    drop(link);
    for mut p in peers {
        let _ = p.kill();
        let _ = p.wait();
    }
    handle.stop();
    thread.join().unwrap().unwrap();
}
