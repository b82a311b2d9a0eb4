//! What the rest of an althold graph says of a controller, without the controller's mathematics:
//! [`Kind`], the one table of the controllers' names and wire numbers, and [`excite`], the
//! excitation signals (their spec text and their generator).
//!
//! **Never**: a dependency. The wire (`althold-wire`), the config and the controllers
//! (`althold-controller`, which re-exports both) all stand on this crate.

pub mod excite;

/// The controllers a host can run: the one table of their wire ids (`Command::controller`,
/// `ControlEvent::controller`) and names (config, CLI, reports).
///
/// ```
/// use althold_controller_spec::Kind;
/// assert_eq!(Kind::parse("gmvss"), Some(Kind::Gmvss));
/// assert_eq!(Kind::Gmvss as u32, 2);
/// assert_eq!(Kind::name_of(1), "p");
/// assert_eq!(Kind::name_of(99), "unknown");
/// ```
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// The Development-Kit baseline.
    P = 1,
    /// GMVSS (the paper's controller).
    Gmvss = 2,
    /// A scripted thrust step.
    OpenLoop = 3,
}

impl Kind {
    /// Every kind, in the order help texts list them.
    pub const ALL: [Kind; 3] = [Kind::Gmvss, Kind::P, Kind::OpenLoop];

    /// Their names, in [`Kind::ALL`] order.
    pub const NAMES: [&'static str; 3] = {
        let mut names = [""; 3];
        let mut i = 0;
        while i < Self::ALL.len() {
            names[i] = Self::ALL[i].name();
            i += 1;
        }
        names
    };

    /// Its name (`p`, `gmvss`, `openloop`).
    pub const fn name(self) -> &'static str {
        match self {
            Kind::P => "p",
            Kind::Gmvss => "gmvss",
            Kind::OpenLoop => "openloop",
        }
    }

    /// The kind called `s`.
    pub fn parse(s: &str) -> Option<Kind> {
        Self::ALL.into_iter().find(|k| k.name() == s)
    }

    /// The kind with wire id `id`.
    pub fn from_u32(id: u32) -> Option<Kind> {
        Self::ALL.into_iter().find(|k| *k as u32 == id)
    }

    /// The name of wire id `id`, `unknown` for none.
    pub fn name_of(id: u32) -> &'static str {
        Self::from_u32(id).map_or("unknown", Kind::name)
    }
}
