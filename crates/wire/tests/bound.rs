//! Frames that would amplify into huge value trees are refused before
//! decoding, within a bounded peak memory; honest frames pass untouched.

use expo_wire::bound::{check, MAX_DEPTH, MAX_ELEMENTS};
use expo_wire::openpi::{decode_frame, encode_value};
use expo_wire::WireError;
use rmpv::Value;

/// Peak resident memory of this process so far, bytes (Linux).
fn peak_rss() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = status.lines().find(|l| l.starts_with("VmHWM:")).unwrap();
    let kb: u64 = line.split_whitespace().nth(1).unwrap().parse().unwrap();
    kb * 1024
}

fn count(v: &Value) -> usize {
    1 + match v {
        Value::Array(a) => a.iter().map(count).sum(),
        Value::Map(m) => m.iter().map(|(k, v)| count(k) + count(v)).sum(),
        _ => 0,
    }
}

/// One test, so that this binary's peak memory is this test's alone.
#[test]
fn amplifying_frames_are_refused_within_bounded_memory_and_honest_ones_pass() {
    // Honest values of every kind: the walk counts what decoding builds.
    let honest = Value::Map(vec![
        (
            Value::from("state"),
            Value::Array(vec![Value::from(0.5f32); 8]),
        ),
        (Value::from("image"), Value::Binary(vec![7u8; 64 * 64 * 3])),
        (
            Value::from("nested"),
            Value::Array(vec![
                Value::Nil,
                Value::from(true),
                Value::from(-3i64),
                Value::from(u64::MAX),
                Value::from(1e300f64),
                Value::Ext(5, vec![1, 2, 3, 4]),
                Value::from("x".repeat(300)),
                Value::Array(vec![Value::from(1); 70_000]),
            ]),
        ),
    ]);
    let bytes = encode_value(&honest);
    assert_eq!(check(&bytes, MAX_ELEMENTS).unwrap(), count(&honest));
    assert_eq!(decode_frame(&bytes, 1 << 30).unwrap(), honest);

    // 30 MiB of nils in one array: 31 million values.
    let n = 30usize << 20;
    let mut nils = vec![0xdd];
    nils.extend_from_slice(&(n as u32).to_be_bytes());
    nils.resize(5 + n, 0xc0);
    let before = peak_rss();
    let err = decode_frame(&nils, 32 << 20).unwrap_err();
    assert!(matches!(err, WireError::TooComplex { .. }), "{err}");
    assert!(err.to_string().contains("bin"), "{err}");
    // An array of maps of nils, and as deep a nesting as fits.
    let mut maps = vec![0xdd];
    maps.extend_from_slice(&((n / 3) as u32).to_be_bytes());
    for _ in 0..n / 3 {
        maps.extend_from_slice(&[0x81, 0xc0, 0xc0]);
    }
    assert!(matches!(
        decode_frame(&maps, 32 << 20).unwrap_err(),
        WireError::TooComplex { .. }
    ));
    let deep = vec![0x91; MAX_DEPTH + 1];
    let err = decode_frame(&[deep, vec![0xc0]].concat(), 1 << 20).unwrap_err();
    assert!(err.to_string().contains("nesting"), "{err}");
    // The largest frame that passes: just under the value limit.
    let mut most = vec![0xdd];
    most.extend_from_slice(&((MAX_ELEMENTS - 1) as u32).to_be_bytes());
    most.resize(5 + MAX_ELEMENTS - 1, 0xc0);
    let v = decode_frame(&most, 32 << 20).unwrap();
    assert_eq!(v.as_array().map(Vec::len), Some(MAX_ELEMENTS - 1));
    drop(v);
    let grew = peak_rss().saturating_sub(before);
    println!("peak RSS grew by {} MiB over the worst frames", grew >> 20);
    assert!(
        grew < 160 << 20,
        "decoding the worst frames grew peak memory by {} MiB",
        grew >> 20
    );

    // Lengths that point past the frame are refused, not trusted.
    let mut huge = vec![0xdd];
    huge.extend_from_slice(&u32::MAX.to_be_bytes());
    huge.push(0xc0);
    let err = decode_frame(&huge, 1 << 20).unwrap_err();
    assert!(err.to_string().contains("claims"), "{err}");
    let mut bin = vec![0xc6];
    bin.extend_from_slice(&u32::MAX.to_be_bytes());
    assert!(decode_frame(&bin, 1 << 20).is_err());
    assert!(decode_frame(&[0xc1], 16).is_err());
    assert!(decode_frame(&[0xc0, 0xc0], 16)
        .unwrap_err()
        .to_string()
        .contains("trailing"));
}
