//! Controller cost (issue 7, figure 4): one GMVSS step, a GMVSS design at Ny = 25, one P step, one
//! step of the whole bank (GMVSS active, P warm).
//! `cargo bench -p althold-controller --bench controller`.

use althold_controller::bank::Bank;
use althold_controller::gmvss::{Gmvss, Tuning, design};
use althold_controller::p::P;
use althold_controller::{Controller, Kind, Model};
use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;

fn benches(c: &mut Criterion) {
    let model = Model::paper();
    let d = design(&model, Tuning::default()).unwrap_or_else(|e| panic!("{e}"));
    c.bench_function("gmvss design (Ny = 25)", |b| {
        b.iter(|| design(black_box(&model), black_box(Tuning::default())))
    });
    let mut g = Gmvss::new(d.clone(), 0.0, 0.0);
    let mut k = 0u64;
    c.bench_function("gmvss step", |b| {
        b.iter(|| {
            k += 1;
            g.step_law(black_box(1.0 + (k % 7) as f64 * 1e-3), black_box(1.0))
        })
    });
    let mut p = P::new(1.0, 0.0);
    c.bench_function("p step", |b| {
        b.iter(|| p.step(black_box(k), black_box(0.98), black_box(1.0)))
    });
    let mut bank = Bank::new(Kind::Gmvss, Gmvss::new(d, 0.0, 0.0), P::new(1.0, 0.0), None)
        .unwrap_or_else(|e| panic!("{e}"));
    c.bench_function("bank step (gmvss active, p warm)", |b| {
        b.iter(|| {
            k += 1;
            bank.step(
                black_box(k),
                black_box(1.0 + (k % 5) as f64 * 1e-3),
                black_box(1.0),
            )
        })
    });
}

criterion_group!(controller, benches);
criterion_main!(controller);
