//! The recording reader behind `report`, `plot` and `export` on arbitrary bytes: it must return
//! a recording or an error, never panic, and never allocate beyond what the input can justify.
//!
//!     cd recorder/fuzz && cargo +nightly fuzz run mcap_reader -- -max_total_time=600 -rss_limit_mb=1024
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = std::path::Path::new("fuzz.mcap");
    let _ = althold_recorder::mcap_io::read_bytes(path, data);
});
