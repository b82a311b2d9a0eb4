#![no_main]
//! Any datagram: the AT parser must not panic, and what it accepts must encode and parse again.
use althold_drone_gateway::protocol::{AT_MAX_DATAGRAM, parse_at};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let parsed = parse_at(data);
    let again: String = parsed.commands.iter().map(|c| c.encode()).collect();
    if again.len() <= AT_MAX_DATAGRAM {
        let reparsed = parse_at(again.as_bytes());
        assert_eq!(reparsed.commands.len(), parsed.commands.len());
        assert_eq!(reparsed.rejected, 0);
    }
});
