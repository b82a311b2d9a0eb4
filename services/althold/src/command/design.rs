//! `althold design`: the GMVSS design of a config and its closed-loop check.

use super::*;
use crate::cli::*;
use althold_studies::sim;
use anyhow::Result;

pub fn run(a: DesignArgs) -> Result<i32> {
    let config = load_config(a.config.as_ref())?;
    let d = althold_controller_node::gmvss_design(&config)?;
    let check = sim::step_check(&sim::check_config(&config)?, 3000)?;
    if a.json {
        let v = serde_json::json!({
            "L": d.l.as_slice(),
            "F": d.f.as_slice(),
            "R": d.r,
            "Ny": d.tuning.ny,
            "lambda": d.tuning.lambda,
            "riccati_iterations": d.riccati_iterations,
            "controller_pole_radius": d.controller_pole_radius(),
            "closed_loop": check,
        });
        println!("{v}");
        return Ok(0);
    }
    let fmt = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:.6}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    println!(
        "GMVSS design: Ny = {}, lambda = {}, Riccati (eq. 11) converged in {} iterations",
        d.tuning.ny, d.tuning.lambda, d.riccati_iterations
    );
    println!(
        "  Kalman gain       L = Aa S Ca' (Ca S Ca' + R)^-1  (eq. 12) = [{}]",
        fmt(d.l.as_slice())
    );
    println!(
        "  predictor gain    F = Aa^(Ny-1) L                 (eq. 9)  = [{}]",
        fmt(d.f.as_slice())
    );
    println!(
        "  state weight      Ca Aa^Ny - Ca F Ca              (eq. 14) = [{}]",
        fmt(&d.kx)
    );
    println!(
        "  R(q^-1) coefficients r_j = Ca Aa^j Ba, j = 0..{} (eq. 27):",
        d.tuning.ny - 1
    );
    for (i, chunk) in d.r.chunks(5).enumerate() {
        println!("    r{:<2}.. {}", i * 5, fmt(chunk));
    }
    let radius = d.controller_pole_radius();
    println!(
        "  the law's own poles (roots of (r0 + lambda) q^(Ny-1) + r1 q^(Ny-2) + ...): max |pole| = {radius:.4}{}",
        if radius > 1.0 {
            ": the controller alone is unstable (a larger lambda or a shorter Ny brings it inside)"
        } else {
            ""
        }
    );
    println!(
        "closed-loop check (noise-free, the link at its base delays, step 0 -> {} m, loop delay d = {}, {} samples): peak {:.4} m at k = {}, final {:.4} m: {}",
        config.controller.reference_m,
        check.loop_delay_samples,
        check.steps,
        check.peak_m,
        check.peak_k,
        check.final_m,
        if check.settled {
            "settled on the reference"
        } else {
            "NOT settled"
        }
    );
    Ok(0)
}
