//! Every device kind driven by a recorded or synthetic input stream.

use expo_core::{Image, Observation};
use expo_hil::device::{GripperMap, Mapping, RawState};
use expo_hil::gamepad::{self, event, Gamepad};
use expo_hil::keyboard::{self, Keyboard};
use expo_hil::source::Replay;
use expo_hil::spacemouse::{self, SpaceMouse};
use expo_hil::{ActionMap, Device, DeviceInput, EngageMode, Label, World};

fn obs() -> Observation {
    let mut cameras = std::collections::BTreeMap::new();
    cameras.insert("side".to_string(), Image::black(4, 4));
    Observation {
        cameras,
        proprio: vec![0.0; 5],
    }
}

fn run(device: &mut dyn Device, ticks: usize) -> Vec<DeviceInput> {
    let o = obs();
    let w = World {
        observation: &o,
        sim: None,
    };
    (0..ticks).map(|_| device.tick(&w).unwrap()).collect()
}

fn report1(x: i16, y: i16, z: i16) -> Vec<u8> {
    let mut r = vec![1u8];
    for v in [x, y, z] {
        r.extend_from_slice(&v.to_le_bytes());
    }
    r
}

#[test]
fn spacemouse_engages_on_motion_and_maps_axes_with_dead_zone_and_signs() {
    let mut rot = vec![2u8];
    for v in [0i16, 0, 175] {
        rot.extend_from_slice(&v.to_le_bytes());
    }
    let mut six = report1(0, 0, 0);
    for v in [350i16, 0, 0] {
        six.extend_from_slice(&v.to_le_bytes());
    }
    let ticks = vec![
        vec![report1(350, 0, 0)],                                       // full +x
        vec![],                                                         // nothing new: state holds
        vec![report1(0, 350, -175), rot],                               // y flipped, z flipped, yaw
        vec![report1(20, 0, 0), vec![2, 0, 0, 0, 0, 0, 0], vec![3, 1]], // dead zone; left button
        vec![vec![3, 0], vec![9, 9, 9]], // released; unknown report ignored
        vec![six],                       // 13-byte report with rotation
    ];
    let mut m = SpaceMouse::new(Replay::new(ticks), spacemouse::default_mapping()).unwrap();
    let out = run(&mut m, 6);
    assert!(out[0].engaged && (out[0].twist[0] - 1.0).abs() < 1e-6);
    assert_eq!(out[1], out[0], "reports are states: the last one holds");
    assert!((out[2].twist[1] + 1.0).abs() < 1e-6, "y is flipped");
    // z: -175/350 = -0.5 raw, dead zone 0.1 -> (0.5-0.1)/0.9, flipped.
    assert!(
        (out[2].twist[2] - 0.4 / 0.9).abs() < 1e-5,
        "{:?}",
        out[2].twist
    );
    assert!(
        (out[2].twist[5] - 0.4 / 0.9).abs() < 1e-5,
        "yaw from report 2"
    );
    assert!(!out[3].engaged, "|x| = 20/350 is inside the dead zone");
    assert_eq!(out[3].gripper, 1.0, "left button closes");
    assert_eq!(out[4].gripper, 0.0);
    assert!(
        (out[5].twist[3] + 1.0).abs() < 1e-6,
        "roll from a 13-byte report"
    );
}

#[test]
fn spacemouse_short_or_foreign_reports_change_nothing() {
    let mut raw = RawState::default();
    assert!(!spacemouse::apply_report(&mut raw, &[1, 2, 3], 350.0));
    assert!(!spacemouse::apply_report(&mut raw, &[], 350.0));
    assert!(!spacemouse::apply_report(
        &mut raw,
        &[7, 1, 1, 1, 1, 1, 1],
        350.0
    ));
    assert_eq!(raw, RawState::default());
}

#[test]
fn gamepad_hold_engages_only_while_held_and_labels_fire_once() {
    let init_axis = {
        let mut e = event(0, 0, false, 1);
        e[6] |= 0x80;
        e.to_vec()
    };
    let ticks = vec![
        vec![init_axis],
        vec![[event(1, -32767, false, 1), event(2, 1, true, 5)].concat()], // stick up + RB
        vec![event(3, 1, true, 0).to_vec()],                               // A: gripper
        vec![[event(4, 0, true, 0), event(5, 0, true, 5)].concat()],       // release A, RB
        vec![event(6, 1, true, 3).to_vec()],                               // Y down
        vec![],                                                            // Y still down
        vec![event(7, 1, true, 6).to_vec()],                               // back: e-stop
    ];
    let mut g = Gamepad::new(Replay::new(ticks), gamepad::default_mapping()).unwrap();
    let out = run(&mut g, 7);
    assert!(!out[0].engaged);
    assert!(out[1].engaged, "RB held");
    assert!(
        (out[1].twist[0] - 1.0).abs() < 1e-4,
        "left stick up is +x: {:?}",
        out[1].twist
    );
    assert!(
        out[2].engaged && out[2].gripper == 1.0,
        "A closed the gripper"
    );
    assert!(!out[3].engaged, "RB released: the policy acts again");
    assert_eq!(out[3].gripper, 1.0, "the gripper toggle stays");
    assert_eq!(out[4].label, Some(Label::Success));
    assert_eq!(out[5].label, None, "a held button labels once");
    assert!(out[6].estop && !out[5].estop);
}

#[test]
fn gamepad_torn_events_are_ignored() {
    let mut raw = RawState::default();
    let mut bytes = event(0, 100, false, 2).to_vec();
    bytes.extend_from_slice(&[1, 2, 3]);
    assert_eq!(gamepad::apply_events(&mut raw, &bytes), 1);
    assert!((raw.axis(2) - 100.0 / 32767.0).abs() < 1e-7);
}

#[test]
fn keyboard_toggles_moves_for_hold_ticks_and_stops_on_ctrl_c() {
    let ticks: Vec<Vec<Vec<u8>>> = vec![
        vec![b" w".to_vec()],     // engage, +x
        vec![],                   // +x still held (hold_ticks 2)
        vec![],                   // expired
        vec![b"\x1b[C".to_vec()], // right arrow: -y
        vec![b"g\r".to_vec()],    // gripper, success
        vec![b"\t".to_vec()],     // discard
        vec![b" ".to_vec()],      // hand back
        vec![vec![0x03]],         // Ctrl-C
    ];
    let mut k = Keyboard::new(Replay::new(ticks), keyboard::default_mapping(), 2).unwrap();
    let out = run(&mut k, 8);
    assert!(out[0].engaged && out[0].twist[0] == 1.0);
    assert!(out[1].engaged && out[1].twist[0] == 1.0);
    assert_eq!(out[2].twist, [0.0; 6]);
    assert_eq!(out[3].twist[1], -1.0);
    assert_eq!(out[4].gripper, 1.0);
    assert_eq!(out[4].label, Some(Label::Success));
    assert_eq!(out[5].label, Some(Label::Discard));
    assert!(!out[6].engaged, "space again hands back");
    assert!(out[7].estop);
}

#[test]
fn keyboard_refuses_hold_mode_with_the_reason() {
    let mut cfg = keyboard::default_mapping();
    cfg.engage = EngageMode::Hold;
    let err = Keyboard::new(Replay::default(), cfg, 3).err().unwrap();
    assert!(
        err.to_string().contains("presses but not releases"),
        "{err}"
    );
}

#[test]
fn mappings_read_from_toml_and_bad_ones_are_named() {
    let text = r#"
        dead_zone = 0.2
        engage = "toggle"
        engage_button = 4
        gripper = { kind = "buttons", close = 0, open = 1 }
        [twist]
        x = { axis = 1, scale = -0.5 }
        yaw = { axis = 3 }
    "#;
    let cfg: expo_hil::MappingConfig = toml::from_str(text).unwrap();
    assert_eq!(cfg.gripper, Some(GripperMap::Buttons { close: 0, open: 1 }));
    let mut m = Mapping::new(cfg.clone()).unwrap();
    let mut raw = RawState::default();
    raw.set_axis(1, 1.0);
    raw.set_axis(3, 0.6);
    raw.set_button(4, true);
    let i = m.apply(&raw);
    assert!(i.engaged, "toggle press");
    assert!((i.twist[0] + 0.5).abs() < 1e-6);
    assert!((i.twist[5] - 0.5).abs() < 1e-6, "(0.6 - 0.2) / 0.8");
    assert!(toml::from_str::<expo_hil::MappingConfig>(&format!("{text}\nbogus = 1")).is_err());
    let mut bad = cfg.clone();
    bad.twist.insert("w".into(), bad.twist["x"].clone());
    assert!(Mapping::new(bad)
        .unwrap_err()
        .to_string()
        .contains("unknown component"));
    let mut bad = cfg;
    bad.engage = EngageMode::Hold;
    bad.engage_button = None;
    assert!(Mapping::new(bad)
        .unwrap_err()
        .to_string()
        .contains("needs mapping.engage_button"));
}

#[test]
fn the_action_map_orders_twist_and_gripper_for_the_env() {
    let map = ActionMap::cube_pick();
    map.validate(5).unwrap();
    assert!(map.validate(4).is_err());
    let input = DeviceInput {
        engaged: true,
        twist: [0.1, 0.2, 0.3, 0.4, 0.5, 0.6],
        gripper: -1.0,
        ..DeviceInput::default()
    };
    assert_eq!(map.action(&input), vec![0.1, 0.2, 0.3, 0.6, -1.0]);
    let direct = DeviceInput {
        action: Some(vec![9.0; 5]),
        ..input
    };
    assert_eq!(map.action(&direct), vec![9.0; 5]);
}

#[test]
fn recordings_parse_as_hex_per_tick() {
    let r = Replay::parse("0101 02ff  # two reads\n\n03\n").unwrap();
    assert_eq!(r.remaining(), 3);
    assert!(Replay::parse("0g")
        .unwrap_err()
        .to_string()
        .contains("line 1"));
    assert!(Replay::parse("012").is_err());
}
