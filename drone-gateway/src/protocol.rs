//! The AR.Drone 2.0 wire protocol, with no I/O: AT commands (ground → drone, UDP 5556) and navdata
//! (drone → ground, UDP 5554), as documented in the vendor SDK and spoken by public clients.
//!
//! Parsers are tolerant of what real clients send that is harmless (NUL padding, a trailing comma,
//! `\n` instead of `\r`, `2147483648` for −0.0) and reject the rest with a count; no input makes
//! them panic (property tests and `cargo fuzz` targets).

use std::fmt::Write;

/// Default ports.
pub const AT_PORT: u16 = 5556;
pub const NAVDATA_PORT: u16 = 5554;
pub const VIDEO_PORT: u16 = 5555;
/// Largest AT datagram the drone accepts.
pub const AT_MAX_DATAGRAM: usize = 1024;

/// `AT*REF` arguments.
pub const REF_LAND: u32 = 290_717_696; // 0x11540000
pub const REF_TAKEOFF: u32 = 290_718_208; // bit 9
pub const REF_EMERGENCY: u32 = 290_717_952; // bit 8

/// Drone state bits (navdata header), `ardrone_api.h`.
pub mod state {
    pub const FLYING: u32 = 1 << 0;
    pub const VIDEO: u32 = 1 << 1;
    pub const CONTROL: u32 = 1 << 3;
    pub const ALTITUDE_CONTROL: u32 = 1 << 4;
    /// Set after a CONFIG, cleared by `AT*CTRL=…,5,0`.
    pub const COMMAND_ACK: u32 = 1 << 6;
    pub const NAVDATA_DEMO: u32 = 1 << 10;
    pub const NAVDATA_BOOTSTRAP: u32 = 1 << 11;
    pub const MOTORS_PROBLEM: u32 = 1 << 12;
    pub const COM_LOST: u32 = 1 << 13;
    /// No AT command for more than 50 ms.
    pub const COM_WATCHDOG: u32 = 1 << 30;
    pub const EMERGENCY: u32 = 1 << 31;
}

/// A float as the AT protocol sends it: the signed int32 of its IEEE-754 bits.
pub fn float_arg(v: f32) -> i32 {
    v.to_bits() as i32
}

/// The float an AT integer argument stands for. Accepts the unsigned spelling some clients send
/// (`2147483648` for −0.0) as the same bits.
pub fn arg_float(text: &str) -> Option<f32> {
    let v: i64 = text.trim().parse().ok()?;
    if !(i32::MIN as i64..=u32::MAX as i64).contains(&v) {
        return None;
    }
    Some(f32::from_bits(v as u32))
}

#[derive(Debug, Clone, PartialEq)]
pub enum AtCommand {
    Ref {
        seq: u32,
        input: u32,
    },
    Pcmd {
        seq: u32,
        flag: i32,
        roll: f32,
        pitch: f32,
        gaz: f32,
        yaw: f32,
    },
    Ftrim {
        seq: u32,
    },
    Config {
        seq: u32,
        key: String,
        value: String,
    },
    Ctrl {
        seq: u32,
        mode: i32,
        arg: i32,
    },
    Comwdg {
        seq: u32,
    },
    /// A well-formed command this module does not model (e.g. `AT*PCMD_MAG`, `AT*CALIB`).
    Other {
        name: String,
        seq: u32,
    },
}

impl AtCommand {
    pub fn seq(&self) -> u32 {
        match self {
            AtCommand::Ref { seq, .. }
            | AtCommand::Pcmd { seq, .. }
            | AtCommand::Ftrim { seq }
            | AtCommand::Config { seq, .. }
            | AtCommand::Ctrl { seq, .. }
            | AtCommand::Comwdg { seq }
            | AtCommand::Other { seq, .. } => *seq,
        }
    }

    /// The command as sent, with its `\r`.
    pub fn encode(&self) -> String {
        let mut s = String::new();
        let _ = match self {
            AtCommand::Ref { seq, input } => write!(s, "AT*REF={seq},{}\r", *input as i32),
            AtCommand::Pcmd {
                seq,
                flag,
                roll,
                pitch,
                gaz,
                yaw,
            } => write!(
                s,
                "AT*PCMD={seq},{flag},{},{},{},{}\r",
                float_arg(*roll),
                float_arg(*pitch),
                float_arg(*gaz),
                float_arg(*yaw)
            ),
            AtCommand::Ftrim { seq } => write!(s, "AT*FTRIM={seq},\r"),
            AtCommand::Config { seq, key, value } => {
                write!(s, "AT*CONFIG={seq},\"{key}\",\"{value}\"\r")
            }
            AtCommand::Ctrl { seq, mode, arg } => write!(s, "AT*CTRL={seq},{mode},{arg}\r"),
            AtCommand::Comwdg { seq } => write!(s, "AT*COMWDG={seq}\r"),
            AtCommand::Other { name, seq } => write!(s, "AT*{name}={seq}\r"),
        };
        s
    }
}

/// What one AT datagram held.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct AtDatagram {
    pub commands: Vec<AtCommand>,
    /// Lines that were not a well-formed command.
    pub rejected: usize,
}

fn split_args(text: &str) -> Option<Vec<String>> {
    // Comma-separated; a quoted argument may contain commas. A trailing comma is harmless.
    let mut out = Vec::new();
    let mut cur = String::new();
    let mut quoted = false;
    let mut was_quoted = false;
    for c in text.chars() {
        match c {
            '"' => {
                quoted = !quoted;
                was_quoted = true;
            }
            ',' if !quoted => {
                out.push(std::mem::take(&mut cur));
                was_quoted = false;
            }
            c => cur.push(c),
        }
    }
    if quoted {
        return None; // an unterminated string
    }
    if !cur.is_empty() || was_quoted {
        out.push(cur);
    }
    Some(out)
}

fn parse_line(line: &str) -> Option<AtCommand> {
    let rest = line.strip_prefix("AT*")?;
    let (name, args) = rest.split_once('=')?;
    if name.is_empty()
        || !name
            .chars()
            .all(|c| c.is_ascii_uppercase() || c.is_ascii_digit() || c == '_')
    {
        return None;
    }
    let args = split_args(args)?;
    let seq: u32 = args.first()?.trim().parse().ok()?;
    let int =
        |i: usize| -> Option<i32> { args.get(i)?.trim().parse::<i64>().ok().map(|v| v as i32) };
    let float = |i: usize| -> Option<f32> { arg_float(args.get(i)?) };
    Some(match name {
        "REF" => AtCommand::Ref {
            seq,
            input: args.get(1)?.trim().parse::<i64>().ok()? as u32,
        },
        "PCMD" => {
            if args.len() != 6 {
                return None;
            }
            AtCommand::Pcmd {
                seq,
                flag: int(1)?,
                roll: float(2)?,
                pitch: float(3)?,
                gaz: float(4)?,
                yaw: float(5)?,
            }
        }
        "FTRIM" => AtCommand::Ftrim { seq },
        "CONFIG" => {
            if args.len() != 3 {
                return None;
            }
            AtCommand::Config {
                seq,
                key: args[1].clone(),
                value: args[2].clone(),
            }
        }
        "CTRL" => AtCommand::Ctrl {
            seq,
            mode: int(1)?,
            arg: int(2).unwrap_or(0),
        },
        "COMWDG" => AtCommand::Comwdg { seq },
        other => AtCommand::Other {
            name: other.to_string(),
            seq,
        },
    })
}

/// Parses one AT datagram: commands separated by `\r` (or `\n`), NUL padding ignored.
pub fn parse_at(bytes: &[u8]) -> AtDatagram {
    let mut out = AtDatagram::default();
    if bytes.len() > AT_MAX_DATAGRAM {
        out.rejected = 1;
        return out;
    }
    let text = String::from_utf8_lossy(bytes);
    for line in text.split(['\r', '\n']) {
        let line = line.trim_matches(|c: char| c == '\0' || c.is_whitespace());
        if line.is_empty() {
            continue;
        }
        match parse_line(line) {
            Some(c) => out.commands.push(c),
            None => out.rejected += 1,
        }
    }
    out
}

/// Navdata header magic.
pub const NAVDATA_HEADER: u32 = 0x5566_7788;
pub const TAG_DEMO: u16 = 0;
pub const TAG_VISION_DETECT: u16 = 16;
pub const TAG_CHECKSUM: u16 = 0xFFFF;
pub const DEMO_SIZE: usize = 148;
pub const VISION_DETECT_SIZE: usize = 328;
/// A demo-mode packet: header 16 + demo 148 + vision_detect 328 + checksum 8.
pub const DEMO_PACKET_LEN: usize = 500;

/// The `navdata_demo` option (the fields althold uses; the rest are zeros on encode).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Demo {
    pub ctrl_state: u32,
    pub battery_pct: u32,
    /// Milli-degrees.
    pub theta: f32,
    pub phi: f32,
    pub psi: f32,
    pub altitude_mm: i32,
    /// mm/s.
    pub vx: f32,
    pub vy: f32,
    pub vz: f32,
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Navdata {
    pub state: u32,
    pub seq: u32,
    pub vision_flag: u32,
    pub demo: Option<Demo>,
}

#[derive(Debug, Clone, PartialEq)]
pub enum NavdataError {
    TooShort(usize),
    BadHeader(u32),
    BadOption { offset: usize, size: usize },
    NoChecksum,
    BadChecksum { computed: u32, reported: u32 },
}

impl std::fmt::Display for NavdataError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            NavdataError::TooShort(n) => write!(f, "{n} bytes is too short for navdata"),
            NavdataError::BadHeader(h) => write!(f, "header {h:#x} is not 0x55667788"),
            NavdataError::BadOption { offset, size } => {
                write!(f, "option at {offset} has impossible size {size}")
            }
            NavdataError::NoChecksum => write!(f, "no checksum option"),
            NavdataError::BadChecksum { computed, reported } => {
                write!(
                    f,
                    "checksum {reported:#x} does not match the bytes ({computed:#x})"
                )
            }
        }
    }
}

impl std::error::Error for NavdataError {}

fn checksum(bytes: &[u8]) -> u32 {
    bytes.iter().fold(0u32, |a, b| a.wrapping_add(*b as u32))
}

fn u32_at(b: &[u8], o: usize) -> u32 {
    u32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]])
}

fn u16_at(b: &[u8], o: usize) -> u16 {
    u16::from_le_bytes([b[o], b[o + 1]])
}

/// Encodes a navdata packet: the header, the demo and vision_detect options if `demo` is given
/// (a 500-byte demo packet, as the drone streams in demo mode), and the checksum.
pub fn encode_navdata(nav: &Navdata) -> Vec<u8> {
    let mut b = Vec::with_capacity(DEMO_PACKET_LEN);
    for v in [NAVDATA_HEADER, nav.state, nav.seq, nav.vision_flag] {
        b.extend_from_slice(&v.to_le_bytes());
    }
    if let Some(d) = nav.demo {
        b.extend_from_slice(&TAG_DEMO.to_le_bytes());
        b.extend_from_slice(&(DEMO_SIZE as u16).to_le_bytes());
        b.extend_from_slice(&d.ctrl_state.to_le_bytes());
        b.extend_from_slice(&d.battery_pct.to_le_bytes());
        for v in [d.theta, d.phi, d.psi] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.extend_from_slice(&d.altitude_mm.to_le_bytes());
        for v in [d.vx, d.vy, d.vz] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        // num_frames, detection and drone camera data: unused, zeros.
        b.resize(16 + DEMO_SIZE, 0);
        b.extend_from_slice(&TAG_VISION_DETECT.to_le_bytes());
        b.extend_from_slice(&(VISION_DETECT_SIZE as u16).to_le_bytes());
        b.resize(16 + DEMO_SIZE + VISION_DETECT_SIZE, 0);
    }
    let sum = checksum(&b);
    b.extend_from_slice(&TAG_CHECKSUM.to_le_bytes());
    b.extend_from_slice(&8u16.to_le_bytes());
    b.extend_from_slice(&sum.to_le_bytes());
    b
}

/// Parses a navdata packet and checks its checksum. Unknown options are skipped by their size.
pub fn parse_navdata(b: &[u8]) -> Result<Navdata, NavdataError> {
    if b.len() < 16 + 8 {
        return Err(NavdataError::TooShort(b.len()));
    }
    let magic = u32_at(b, 0);
    if magic != NAVDATA_HEADER {
        return Err(NavdataError::BadHeader(magic));
    }
    let mut nav = Navdata {
        state: u32_at(b, 4),
        seq: u32_at(b, 8),
        vision_flag: u32_at(b, 12),
        demo: None,
    };
    let mut o = 16;
    while o + 4 <= b.len() {
        let tag = u16_at(b, o);
        let size = u16_at(b, o + 2) as usize;
        if size < 4 || o + size > b.len() {
            return Err(NavdataError::BadOption { offset: o, size });
        }
        match tag {
            TAG_CHECKSUM => {
                if size != 8 {
                    return Err(NavdataError::BadOption { offset: o, size });
                }
                let computed = checksum(&b[..o]);
                let reported = u32_at(b, o + 4);
                if computed != reported {
                    return Err(NavdataError::BadChecksum { computed, reported });
                }
                return Ok(nav);
            }
            TAG_DEMO if size == DEMO_SIZE => {
                let f =
                    |k: usize| f32::from_le_bytes(b[o + k..o + k + 4].try_into().unwrap_or([0; 4]));
                nav.demo = Some(Demo {
                    ctrl_state: u32_at(b, o + 4),
                    battery_pct: u32_at(b, o + 8),
                    theta: f(12),
                    phi: f(16),
                    psi: f(20),
                    altitude_mm: u32_at(b, o + 24) as i32,
                    vx: f(28),
                    vy: f(32),
                    vz: f(36),
                });
            }
            _ => {}
        }
        o += size;
    }
    Err(NavdataError::NoChecksum)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn floats_travel_as_int32_bits() {
        assert_eq!(float_arg(0.5), 1_056_964_608);
        assert_eq!(float_arg(-0.5), -1_090_519_040);
        assert_eq!(arg_float("-1090519040"), Some(-0.5));
        let neg_zero = arg_float("2147483648").unwrap();
        assert!(neg_zero == 0.0 && neg_zero.is_sign_negative());
        assert_eq!(arg_float("99999999999"), None);
    }

    #[test]
    fn ragged_client_input_is_tolerated() {
        let mut d = b"AT*COMWDG=5,\rAT*PCMD=6,1,0,0,1056964608,0\r".to_vec();
        d.resize(150, 0); // NUL padding to 150 bytes
        let p = parse_at(&d);
        assert_eq!(p.rejected, 0);
        assert_eq!(p.commands[0], AtCommand::Comwdg { seq: 5 });
        assert!(matches!(p.commands[1], AtCommand::Pcmd { seq: 6, gaz, .. } if gaz == 0.5));
        let p = parse_at(
            b"AT*CONFIG=7,\"general:navdata_demo\",\"TRUE\"\nAT*CONFIG=8,general:navdata_demo\r",
        );
        assert_eq!(
            (p.commands.len(), p.rejected),
            (1, 1),
            "a CONFIG without its value is malformed"
        );
        let p = parse_at(b"AT*CONFIG=9,\"unterminated\rAT*PCMD=10,1,0\rGARBAGE\rAT*REF=x,1\r");
        assert_eq!((p.commands.len(), p.rejected), (0, 4));
        assert_eq!(parse_at(&[b'A'; 2000]).rejected, 1, "over 1024 bytes");
    }

    #[test]
    fn demo_packet_is_500_bytes_with_a_valid_checksum() {
        let nav = Navdata {
            state: state::FLYING | state::NAVDATA_DEMO,
            seq: 42,
            vision_flag: 1,
            demo: Some(Demo {
                altitude_mm: 1234,
                battery_pct: 80,
                ..Default::default()
            }),
        };
        let b = encode_navdata(&nav);
        assert_eq!(b.len(), DEMO_PACKET_LEN);
        assert_eq!(parse_navdata(&b), Ok(nav));
        let mut bad = b.clone();
        bad[40] ^= 1;
        assert!(matches!(
            parse_navdata(&bad),
            Err(NavdataError::BadChecksum { .. })
        ));
        let boot = encode_navdata(&Navdata {
            state: state::NAVDATA_BOOTSTRAP,
            ..Default::default()
        });
        assert_eq!(boot.len(), 24);
        assert!(parse_navdata(&boot).unwrap().demo.is_none());
    }

    /// Found by `cargo fuzz`: three demo options, one with a NaN float, unknown tags, a valid
    /// checksum. It parses; it re-encodes to the same bytes (NaN compared by bits).
    #[test]
    fn fuzz_found_nan_demo_round_trips_by_bytes() {
        let data = include_bytes!("../tests/data/navdata-nan-demo.bin");
        let nav = parse_navdata(data).unwrap();
        assert!(nav.demo.unwrap().phi.is_nan());
        let bytes = encode_navdata(&nav);
        assert_eq!(encode_navdata(&parse_navdata(&bytes).unwrap()), bytes);
    }

    fn any_command() -> impl Strategy<Value = AtCommand> {
        let f = any::<u32>().prop_map(f32::from_bits);
        let key = "[a-z_:]{1,24}";
        prop_oneof![
            (any::<u32>(), any::<u32>()).prop_map(|(seq, input)| AtCommand::Ref { seq, input }),
            (
                any::<u32>(),
                any::<i32>(),
                f.clone(),
                f.clone(),
                f.clone(),
                f
            )
                .prop_map(|(seq, flag, roll, pitch, gaz, yaw)| AtCommand::Pcmd {
                    seq,
                    flag,
                    roll,
                    pitch,
                    gaz,
                    yaw
                }),
            any::<u32>().prop_map(|seq| AtCommand::Ftrim { seq }),
            (any::<u32>(), key, "[A-Za-z0-9_.:-]{0,16}")
                .prop_map(|(seq, key, value)| AtCommand::Config { seq, key, value }),
            (any::<u32>(), any::<i32>(), any::<i32>())
                .prop_map(|(seq, mode, arg)| AtCommand::Ctrl { seq, mode, arg }),
            any::<u32>().prop_map(|seq| AtCommand::Comwdg { seq }),
        ]
    }

    fn same(a: &AtCommand, b: &AtCommand) -> bool {
        // NaN != NaN: compare floats by their bits.
        match (a, b) {
            (
                AtCommand::Pcmd {
                    seq,
                    flag,
                    roll,
                    pitch,
                    gaz,
                    yaw,
                },
                AtCommand::Pcmd {
                    seq: s2,
                    flag: f2,
                    roll: r2,
                    pitch: p2,
                    gaz: g2,
                    yaw: y2,
                },
            ) => {
                seq == s2
                    && flag == f2
                    && [roll, pitch, gaz, yaw].map(|v| v.to_bits())
                        == [r2, p2, g2, y2].map(|v| v.to_bits())
            }
            _ => a == b,
        }
    }

    proptest! {
        #[test]
        fn at_commands_round_trip(cmds in prop::collection::vec(any_command(), 1..8)) {
            let datagram: String = cmds.iter().map(AtCommand::encode).collect();
            prop_assume!(datagram.len() <= AT_MAX_DATAGRAM);
            let p = parse_at(datagram.as_bytes());
            prop_assert_eq!(p.rejected, 0);
            prop_assert_eq!(p.commands.len(), cmds.len());
            for (a, b) in cmds.iter().zip(&p.commands) {
                prop_assert!(same(a, b), "{:?} vs {:?}", a, b);
            }
        }

        #[test]
        fn navdata_round_trips(state in any::<u32>(), seq in any::<u32>(), alt in any::<i32>(), demo in any::<bool>()) {
            let nav = Navdata { state, seq, vision_flag: 0, demo: demo.then_some(Demo { altitude_mm: alt, ..Default::default() }) };
            prop_assert_eq!(parse_navdata(&encode_navdata(&nav)), Ok(nav));
        }

        #[test]
        fn any_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..1500)) {
            let _ = parse_at(&bytes);
            let _ = parse_navdata(&bytes);
        }

        #[test]
        fn corrupted_navdata_never_panics(flip in 0usize..500, bit in 0u8..8) {
            let mut b = encode_navdata(&Navdata { demo: Some(Demo::default()), ..Default::default() });
            b[flip] ^= 1 << bit;
            let _ = parse_navdata(&b);
        }
    }
}
