//! `runtime::catch_termination_early` loses no stop request: a SIGTERM caught before a second
//! call is still seen after it. Its own test binary: a SIGTERM here must not stop other tests.

use iceoryx2_bb_posix::signal::SignalHandler;

#[test]
fn a_caught_termination_survives_a_second_call() {
    althold_runtime::runtime::catch_termination_early();
    assert!(!SignalHandler::termination_requested());
    // The handler installed above catches it (the process is not ended).
    althold_runtime::sys::raise(althold_runtime::sys::Signal::TERM);
    althold_runtime::runtime::catch_termination_early();
    assert!(SignalHandler::termination_requested());
    // Read once, it is gone.
    assert!(!SignalHandler::termination_requested());
}
