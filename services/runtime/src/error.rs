//! The error of the contract's service API ([`crate::ports`], [`crate::control`]): what was being
//! done on which service, with iceoryx2's own error kept as the source, so a caller can tell a
//! refused open from a missing answer and downcast to iceoryx2's error.

use core::time::Duration;

/// What went wrong with a graph service.
#[derive(Debug)]
pub enum Error {
    /// iceoryx2 refused an operation on a service (open or create it, create a port, send,
    /// receive); `source` is iceoryx2's error.
    Service {
        /// The service's full name.
        service: String,
        /// What was being done, in words ("cannot open service \"gnc/0/command\"").
        what: String,
        /// iceoryx2's error.
        source: Box<dyn std::error::Error + Send + Sync + 'static>,
    },
    /// A control-plane request got no answer in time.
    NoAnswer {
        /// The control plane's full name.
        service: String,
        /// How long the caller waited.
        waited: Duration,
    },
    /// A port was used for what it was not opened for (a polled subscriber has no listener).
    Misuse(String),
    /// A lossless publisher that iceoryx2 could not connect to every subscriber of its service,
    /// however often it was made again: what it sends would not reach them all.
    Unconnected {
        /// The service's full name.
        service: String,
        /// The connections that failed at the last attempt.
        failed: u32,
        /// How many times the publisher was made.
        attempts: u32,
    },
}

impl Error {
    pub(crate) fn service(
        service: &str,
        what: String,
        source: impl std::error::Error + Send + Sync + 'static,
    ) -> Self {
        Error::Service {
            service: service.to_string(),
            what,
            source: Box::new(source),
        }
    }
}

impl core::fmt::Display for Error {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Error::Service { what, .. } => f.write_str(what),
            Error::NoAnswer { service, waited } => write!(
                f,
                "no answer from {service:?} within {:.1} s (is the graph running?)",
                waited.as_secs_f64()
            ),
            Error::Misuse(what) => f.write_str(what),
            Error::Unconnected {
                service,
                failed,
                attempts,
            } => write!(
                f,
                "cannot connect a publisher on {service:?} to every subscriber: {failed} \
                 connection(s) failed at the last of {attempts} attempts (the warnings above say \
                 which)"
            ),
        }
    }
}

impl std::error::Error for Error {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Error::Service { source, .. } => Some(source.as_ref()),
            _ => None,
        }
    }
}

/// The contract's service API result.
pub type Result<T, E = Error> = core::result::Result<T, E>;
