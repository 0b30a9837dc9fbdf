//! `norm_stats.json` and the normalisations, against hand computations.

use expo_pi05::norm::{parse_norm_stats, Normalization};

const STATS: &str = r#"{"norm_stats": {
  "state":   {"mean": [0.5, -1.0], "std": [2.0, 0.5], "q01": [-1.0, 0.0], "q99": [3.0, 0.5]},
  "actions": {"mean": [0.0], "std": [1.0]}
}}"#;

#[test]
fn quantile_and_z_score_match_hand_values_and_invert() {
    let stats = parse_norm_stats(STATS, "stats").unwrap();
    let s = &stats["state"];
    // (1 - (-1)) / (3 - (-1) + 1e-6) * 2 - 1 = 2 / 4.000001 * 2 - 1
    let q = s.normalize(&[1.0, 0.5], Normalization::Quantile).unwrap();
    assert!((q[0] - (2.0 / 4.000_001 * 2.0 - 1.0)).abs() < 1e-12);
    assert!((q[1] - (0.5 / 0.500_001 * 2.0 - 1.0)).abs() < 1e-12);
    // The 1st percentile maps to -1.
    let q = s.normalize(&[-1.0], Normalization::Quantile).unwrap();
    assert_eq!(q, vec![-1.0]);
    let z = s.normalize(&[2.5, -1.5], Normalization::ZScore).unwrap();
    assert!((z[0] - 2.0 / 2.000_001).abs() < 1e-12);
    assert!((z[1] - (-0.5 / 0.500_001)).abs() < 1e-12);
    for how in [Normalization::Quantile, Normalization::ZScore] {
        let x = [0.3, 0.2];
        let back = s.unnormalize(&s.normalize(&x, how).unwrap(), how).unwrap();
        assert!(
            back.iter().zip(x).all(|(a, b)| (a - b).abs() < 1e-9),
            "{how:?} {back:?}"
        );
    }
    // Padding dimensions of a model's output pass through (quantile).
    let padded = s
        .unnormalize(&[-1.0, -1.0, 0.7], Normalization::Quantile)
        .unwrap();
    assert_eq!(padded[2], 0.7);
    assert_eq!(padded[0], -1.0);
}

#[test]
fn bad_statistics_are_refused_with_the_reason() {
    let stats = parse_norm_stats(STATS, "stats").unwrap();
    let msg = stats["actions"]
        .normalize(&[0.0], Normalization::Quantile)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("needs q01 and q99"), "{msg}");
    let msg = stats["state"]
        .normalize(&[0.0, 0.0, 0.0], Normalization::ZScore)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("at most 2 values"), "{msg}");
    let msg = parse_norm_stats(r#"{"stats": {}}"#, "f.json")
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("f.json") && msg.contains("norm_stats"),
        "{msg}"
    );
    let uneven = r#"{"norm_stats": {"state": {"mean": [0.0, 1.0], "std": [1.0]}}}"#;
    let msg = parse_norm_stats(uneven, "f.json").unwrap_err().to_string();
    assert!(msg.contains("same length"), "{msg}");
}

#[test]
fn lerobot_normaliser_files_give_lerobots_own_numbers() {
    use std::path::Path;
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/lerobot-norm");
    let golden: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("golden.json")).unwrap()).unwrap();
    let vec = |k: &str| -> Vec<f64> {
        golden[k]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect()
    };
    // The directory, or its policy_preprocessor.json, are both read.
    for path in [dir.clone(), dir.join("policy_preprocessor.json")] {
        let stats = expo_pi05::norm::load_norm_stats(&path).unwrap();
        let state = stats["state"]
            .normalize(&vec("state_in"), Normalization::Quantile)
            .unwrap();
        let action = stats["actions"]
            .normalize(&vec("action_in"), Normalization::Quantile)
            .unwrap();
        // Exact to float32 rounding: openpi's `+ 1e-6` would be off by
        // 7.5e-7 in the state's first value.
        for (got, want) in state.iter().zip(vec("state_norm")) {
            assert!((got - want).abs() < 1e-9, "state {state:?}");
        }
        for (got, want) in action.iter().zip(vec("action_norm")) {
            assert!((got - want).abs() < 1e-9, "action {action:?}");
        }
        let mut as_openpi = stats["state"].clone();
        as_openpi.lerobot_eps = None;
        let other = as_openpi
            .normalize(&vec("state_in"), Normalization::Quantile)
            .unwrap();
        assert!((other[0] - vec("state_norm")[0]).abs() > 1e-7, "{other:?}");
        // Where q01 == q99 LeRobot divides by its eps (1e-8), not 1e-6 more.
        let back = stats["actions"]
            .unnormalize(&action, Normalization::Quantile)
            .unwrap();
        assert!((back[0] - vec("action_in")[0]).abs() < 1e-9, "{back:?}");
    }
    // openpi's file keeps openpi's formula: + 1e-6 in the denominator.
    let openpi = parse_norm_stats(STATS, "stats").unwrap();
    assert_eq!(openpi["state"].lerobot_eps, None);
    // A preprocessor without a normaliser step is refused by name.
    let tmp = tempfile::tempdir().unwrap();
    std::fs::write(
        tmp.path().join("policy_preprocessor.json"),
        r#"{"name": "policy_preprocessor", "steps": [{"registry_name": "tokenizer_processor"}]}"#,
    )
    .unwrap();
    let err = expo_pi05::norm::load_norm_stats(tmp.path())
        .unwrap_err()
        .to_string();
    assert!(err.contains("normalizer_processor"), "{err}");
}
