//! The openpi-client package (PyPI) drives `expo-ft serve` unchanged.
//! Runs when scripts/setup.sh installed it into .deps/openpi-client;
//! otherwise it says why it is skipped.

mod common;

use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

use expo_learner::Trainer;
use expo_serve::{ServeOptions, Server};

#[test]
fn openpi_client_gets_actions_and_errors_from_the_server() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let deps = root.join(".deps/openpi-client");
    if !deps.join("openpi_client").exists() {
        eprintln!(
            "skipped: openpi-client is not installed in {} (scripts/setup.sh installs it)",
            deps.display()
        );
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let trainer = Trainer::open(common::tiny(10_000), dir.path(), false, false).unwrap();
    let mut opts = ServeOptions::loopback(0);
    opts.dead_after = Duration::from_secs(30);
    let server = Server::bind(trainer, opts).unwrap();
    let handle = server.handle().unwrap();
    let thread = std::thread::spawn(move || server.run());
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/python/openpi_drive.py");
    let out = Command::new(std::env::var("PYTHON").unwrap_or_else(|_| "python3".into()))
        .arg(&script)
        .arg(handle.addr.port().to_string())
        .env("PYTHONPATH", &deps)
        .output()
        .unwrap();
    handle.stop();
    thread.join().unwrap().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(v["metadata_action_dim"], 5);
    assert_eq!(v["shape"], serde_json::json!([4, 5]));
    assert_eq!(v["dtype"], "float32");
    assert_eq!(v["finite"], true);
    assert!(v["infer_ms"].as_f64().unwrap() > 0.0);
    let err = v["error"].as_str().unwrap();
    assert!(
        err.contains("observation/image") && err.contains("[3, 16, 16]"),
        "{err}"
    );
    assert_eq!(v["again_shape"], serde_json::json!([4, 5]));
}
