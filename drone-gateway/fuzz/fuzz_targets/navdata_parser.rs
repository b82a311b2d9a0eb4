#![no_main]
//! Any datagram: the navdata parser must not panic, and what it accepts must encode and parse again.
use althold_drone_gateway::protocol::{encode_navdata, parse_navdata};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(nav) = parse_navdata(data) {
        assert_eq!(parse_navdata(&encode_navdata(&nav)), Ok(nav));
    }
});
