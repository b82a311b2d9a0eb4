//! A bank of controllers that all observe every sample, so any of them can take over at the next
//! sample boundary without a bump.
//!
//! Every sample exactly one controller (the active one) decides u(k); then every controller takes in
//! y(k) and the applied increment Δu(k) = u(k) − u(k−1). GMVSS is incremental, so after a switch it
//! continues from the last applied thrust by construction, with a filter and Δu history that are
//! current; P gets a decaying bias that starts at the gap (see [`crate::p`]). A switch requested
//! between samples takes effect at the next one, so no sample gets two commands or none.

use crate::gmvss::{Design, Gmvss};
use crate::openloop::OpenLoop;
use crate::p::P;
use crate::{ControlOutput, Controller, DesignError, Kind, saturate};

#[derive(Debug, Clone)]
pub struct Bank {
    gmvss: Gmvss,
    p: P,
    openloop: Option<OpenLoop>,
    active: Kind,
    /// The thrust applied last, u(k−1), excitation included.
    u_last: f64,
    /// The excitation in u(k−1), and the one to add to the next decision (`crate::excite`).
    e_last: f64,
    e_next: f64,
    pub switches: u64,
    pub retunes: u64,
}

/// Why the bank refuses a controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BankError {
    /// The openloop controller is made with its script, at the start.
    OpenLoopWithoutScript,
    /// The openloop controller is a scripted input, not one to switch to in flight.
    OpenLoopInFlight,
}

impl std::fmt::Display for BankError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            BankError::OpenLoopWithoutScript => "openloop needs its script",
            BankError::OpenLoopInFlight => {
                "openloop is a scripted input; select it at startup with --controller openloop"
            }
        })
    }
}

impl std::error::Error for BankError {}

impl Bank {
    /// `openloop` is only available if given here (it is a scripted test input, not a controller to
    /// switch to in flight).
    pub fn new(
        active: Kind,
        gmvss: Gmvss,
        p: P,
        openloop: Option<OpenLoop>,
    ) -> Result<Bank, BankError> {
        if active == Kind::OpenLoop && openloop.is_none() {
            return Err(BankError::OpenLoopWithoutScript);
        }
        Ok(Bank {
            u_last: gmvss.last_u(),
            e_last: 0.0,
            e_next: 0.0,
            gmvss,
            p,
            openloop,
            active,
            switches: 0,
            retunes: 0,
        })
    }

    pub fn active(&self) -> Kind {
        self.active
    }

    pub fn gmvss(&self) -> &Gmvss {
        &self.gmvss
    }

    pub fn p(&self) -> &P {
        &self.p
    }

    /// The last applied thrust u(k−1).
    pub fn last_u(&self) -> f64 {
        self.u_last
    }

    /// Adds `e` to the next decided thrust (inside the saturation): the identification
    /// excitation e(k). The controllers' own level carries on underneath it: GMVSS's increments
    /// and P's transfer bias see u(k−1) − e(k−1), and its filter the applied thrust, so the
    /// excitation neither winds the law up nor makes a switch bump.
    pub fn excite(&mut self, e: f64) {
        self.e_next = if e.is_finite() { e } else { 0.0 };
    }

    /// The excitation in the last applied thrust.
    pub fn last_excitation(&self) -> f64 {
        self.e_last
    }

    /// Makes `to` the active controller from the next sample on. Switching to the active one is a
    /// no-op (not counted).
    pub fn switch(&mut self, to: Kind) -> Result<(), BankError> {
        if to == self.active {
            return Ok(());
        }
        if to == Kind::OpenLoop {
            return Err(BankError::OpenLoopInFlight);
        }
        if to == Kind::P {
            self.p.activate();
        }
        self.active = to;
        self.switches += 1;
        Ok(())
    }

    /// Picks up a flight in progress (after a restart): the plant holds thrust `u` at altitude `y`.
    pub fn resync_start(&mut self, y: f64, u: f64) {
        let u = saturate(u);
        self.gmvss.reset(y, u);
        self.p.observe(u - self.e_next);
        self.u_last = u;
        self.e_last = self.e_next;
    }

    /// Takes in a sample without deciding anything: y(k) and the thrust the plant applied
    /// (the excitation set by [`Bank::excite`] included in it, if any).
    pub fn observe(&mut self, y: f64, u_applied: f64) {
        let u = saturate(u_applied);
        self.gmvss.commit(y, u - self.u_last);
        self.p.observe(u - self.e_next);
        self.u_last = u;
        self.e_last = self.e_next;
    }

    /// The resync is over and control starts: P needs its transfer bias as after a switch.
    pub fn resume_control(&mut self) {
        if self.active == Kind::P {
            self.p.activate();
        }
    }

    /// A sample whose measurement was lost: no command is issued for it; GMVSS predicts.
    pub fn predict_missing(&mut self) {
        self.gmvss.predict_missing();
    }

    /// The thrust applied `lag` samples ago differed from the commanded one by `delta`.
    pub fn correct(&mut self, lag: usize, delta: f64) {
        self.gmvss.correct(lag, delta);
    }

    /// Swaps in a new GMVSS design (new Ny, λ) from the next sample on, keeping its filter state.
    pub fn retune(&mut self, design: Design) -> Result<(), DesignError> {
        self.gmvss.retune(design)?;
        self.retunes += 1;
        Ok(())
    }
}

impl Controller for Bank {
    fn kind(&self) -> Kind {
        self.active
    }

    fn step(&mut self, k: u64, y: f64, y_r: f64) -> ControlOutput {
        let e = self.e_next;
        let u = match self.active {
            Kind::Gmvss => saturate(self.u_last - self.e_last + self.gmvss.propose(y, y_r) + e),
            Kind::P => saturate(self.p.law(y, y_r) + e),
            Kind::OpenLoop => match self.openloop.as_mut() {
                Some(o) => saturate(o.step(k, y, y_r).u + e),
                None => self.u_last,
            },
        };
        let du = u - self.u_last;
        self.gmvss.commit(y, du);
        self.p.observe(u - e);
        self.u_last = u;
        self.e_last = e;
        ControlOutput { u, du }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Model;
    use crate::gmvss::{Tuning, design};

    fn bank(active: Kind) -> Bank {
        let d = design(&Model::paper(), Tuning::default()).unwrap();
        Bank::new(
            active,
            Gmvss::new(d, 0.0, 0.0),
            P::new(1.0, 0.0).with_bumpless(30.0),
            None,
        )
        .unwrap()
    }

    /// A first-order stand-in for the plant, enough to exercise the transfer logic.
    fn plant(y: f64, u: f64) -> f64 {
        0.97 * y + 0.05 * u
    }

    #[test]
    fn gmvss_in_a_bank_equals_gmvss_alone() {
        let d = design(&Model::paper(), Tuning::default()).unwrap();
        let mut alone = Gmvss::new(d, 0.0, 0.0);
        let mut b = bank(Kind::Gmvss);
        let mut y = 0.0;
        for k in 0..300 {
            let a = alone.step_law(y, 1.0);
            let o = b.step(k, y, 1.0);
            assert_eq!(a, o);
            y = plant(y, o.u);
        }
    }

    #[test]
    fn switches_continue_from_the_last_applied_thrust() {
        let mut b = bank(Kind::Gmvss);
        let mut y = 0.0;
        let mut last = ControlOutput { u: 0.0, du: 0.0 };
        for k in 0..400u64 {
            if k == 200 {
                b.switch(Kind::P).unwrap();
            }
            if k == 300 {
                b.switch(Kind::Gmvss).unwrap();
            }
            let o = b.step(k, y, 1.0);
            if k == 200 {
                assert!(
                    (o.u - last.u).abs() < 1e-12,
                    "P's first command is the last thrust"
                );
                assert_eq!(b.active(), Kind::P);
            }
            if k == 300 {
                assert!(
                    (o.u - (last.u + o.du)).abs() < 1e-15,
                    "GMVSS continues incrementally"
                );
            }
            last = o;
            y = plant(y, o.u);
        }
        assert_eq!(b.switches, 2);
        b.switch(Kind::Gmvss).unwrap();
        assert_eq!(
            b.switches, 2,
            "switching to the active controller changes nothing"
        );
        assert!(b.switch(Kind::OpenLoop).is_err());
    }

    #[test]
    fn an_inactive_gmvss_stays_warm() {
        // GMVSS observing a P-controlled flight has the same filter state as one that watched the
        // same samples and increments directly.
        let d = design(&Model::paper(), Tuning::default()).unwrap();
        let mut b = bank(Kind::P);
        let mut shadow = Gmvss::new(d, 0.0, 0.0);
        let mut y = 0.0;
        for k in 0..100 {
            let o = b.step(k, y, 1.0);
            shadow.commit(y, o.du);
            y = plant(y, o.u);
        }
        assert_eq!(b.gmvss().state(), shadow.state());
        assert_eq!(b.gmvss().last_u(), b.last_u());
    }

    /// The excitation rides on the law: every applied thrust is the law's own level plus e(k),
    /// the level is not wound up by it (GMVSS under ±0.1 holds the same mean thrust as without),
    /// and a switch under excitation moves u by no more than the excitation's own change.
    #[test]
    fn excitation_adds_to_the_law_without_winding_it_up_or_bumping_a_switch() {
        let mut quiet = bank(Kind::Gmvss);
        let mut excited = bank(Kind::Gmvss);
        let (mut yq, mut ye) = (0.5, 0.5);
        let mut exciter = crate::excite::Exciter::new(
            crate::excite::Excitation::parse("prbs:0.1:p=0.2", 0.065).unwrap(),
            3,
            0,
        );
        let (mut sum_q, mut sum_e) = (0.0, 0.0);
        let mut last = 0.0;
        for k in 0..4000 {
            let e = exciter.value(k);
            excited.excite(e);
            if k == 3000 {
                excited.switch(Kind::P).unwrap();
            }
            let oq = quiet.step(k, yq, 1.0);
            let oe = excited.step(k, ye, 1.0);
            if k == 3000 {
                let jump = (oe.u - last).abs();
                assert!(jump <= 0.2 + 0.05, "the switch moved u by {jump}");
            }
            if (500..3000).contains(&k) {
                sum_q += oq.u;
                sum_e += oe.u - e;
            }
            assert_eq!(excited.last_excitation(), e);
            last = oe.u;
            yq = plant(yq, oq.u);
            ye = plant(ye, oe.u);
        }
        let (mq, me) = (sum_q / 2500.0, sum_e / 2500.0);
        assert!(
            (mq - me).abs() < 0.02,
            "mean law thrust {mq} quiet, {me} excited"
        );
    }
}
