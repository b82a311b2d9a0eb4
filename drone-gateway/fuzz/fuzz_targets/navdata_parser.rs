#![no_main]
//! Any datagram: the navdata parser must not panic, and what it accepts must encode and parse
//! again to the same thing (compared as bytes: a demo float may be NaN, and NaN != NaN).
use althold_drone_gateway::protocol::{encode_navdata, parse_navdata};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(nav) = parse_navdata(data) {
        let bytes = encode_navdata(&nav);
        let again = parse_navdata(&bytes).expect("an encoded packet parses");
        assert_eq!(encode_navdata(&again), bytes);
    }
});
