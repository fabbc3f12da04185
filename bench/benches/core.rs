//! Per-sample cost of the model and the compensator, each beside the forward-Euler baseline,
//! measured in one run. Run: `cargo bench -p piezolin-bench --bench core`.
//!
//! Inputs are the paper's 80 V / 80 µm sine at 1 Hz sampled at 1 kHz: realistic per-sample
//! voltage steps with reversals. Each iteration processes a block of samples and throughput is
//! set per sample, so criterion's time per element is the cost of one step.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use piezolin_bench::sine;
use piezolin_core::{
    BendingMode, BoucWen, BoucWenParams, Compensator, CreepMode, Model, ModelCompensator, ModelParams, PrefilterOptions,
};
use piezolin_sim::{Plant, PlantParams};

const BLOCK: usize = 1000;
const BATCH: usize = 1_000_000;

fn paper() -> BoucWen {
    BoucWen::new(BoucWenParams::PAPER).expect("paper parameters are valid")
}

/// The complete model of issue 10's goals at 10 kHz: paper hysteresis, creep one mode per
/// third of a decade from 10 ms to 10⁴ s (19 modes, ~1.5 %/decade), 1 ms lag, 800 Hz mode.
fn full_model() -> Model {
    let creep = (0..19)
        .map(|i| CreepMode { k_um_per_v: 0.015 * 1.6 / 3.0, tau_s: 0.01 * 10f64.powf(f64::from(i) / 3.0) })
        .collect();
    let params = ModelParams {
        creep,
        lag_tau_s: Some(1e-3),
        bending: Some(BendingMode { freq_hz: 800.0, damping: 0.02 }),
        ..ModelParams::hysteresis_only(BoucWenParams::PAPER)
    };
    Model::new(params, 10_000.0).expect("valid model")
}

fn step(c: &mut Criterion) {
    let u = sine(80.0, 1.0, 1000.0, BLOCK);
    let yr = sine(80.0, 1.0, 1000.0, BLOCK);
    let mut g = c.benchmark_group("step");
    g.throughput(Throughput::Elements(BLOCK as u64));
    g.bench_function("model_euler_baseline", |b| {
        let mut m = paper();
        b.iter(|| {
            for &x in &u {
                black_box(m.step_euler(black_box(x)));
            }
        });
    });
    g.bench_function("model_exact", |b| {
        let mut m = paper();
        b.iter(|| {
            for &x in &u {
                black_box(m.step(black_box(x)));
            }
        });
    });
    g.bench_function("compensator_delayed_baseline", |b| {
        let mut comp = Compensator::new(paper(), -80.0, 80.0, true).unwrap();
        b.iter(|| {
            for &r in &yr {
                black_box(comp.step(black_box(r)));
            }
        });
    });
    g.bench_function("compensator", |b| {
        let mut comp = Compensator::new(paper(), -80.0, 80.0, false).unwrap();
        b.iter(|| {
            for &r in &yr {
                black_box(comp.step(black_box(r)));
            }
        });
    });
    // Same reference sampled at 10 kHz (the rate the full model is built for).
    let yr_10k = sine(80.0, 1.0, 10_000.0, BLOCK);
    g.bench_function("compensator_10k", |b| {
        let mut comp = Compensator::new(paper(), -80.0, 80.0, false).unwrap();
        b.iter(|| {
            for &r in &yr_10k {
                black_box(comp.step(black_box(r)));
            }
        });
    });
    g.bench_function("compensator_full_10k", |b| {
        let mut comp = ModelCompensator::new(&full_model(), -80.0, 80.0, PrefilterOptions::default()).unwrap();
        b.iter(|| {
            for &r in &yr_10k {
                black_box(comp.step(black_box(r)));
            }
        });
    });
    g.finish();
}

fn batch(c: &mut Criterion) {
    let u = sine(80.0, 1.0, 10_000.0, BATCH);
    let mut out = vec![0.0; BATCH];
    let mut g = c.benchmark_group("batch_1M");
    g.throughput(Throughput::Elements(BATCH as u64));
    g.sample_size(20);
    g.bench_function("simulate", |b| {
        let mut m = paper();
        b.iter(|| m.simulate_into(black_box(&u), &mut out));
    });
    g.bench_function("compensate", |b| {
        let mut comp = Compensator::new(paper(), -80.0, 80.0, false).unwrap();
        b.iter(|| comp.compensate_into(black_box(&u), &mut out));
    });
    g.bench_function("plant_run_default", |b| {
        let mut plant = Plant::new(PlantParams::default()).unwrap();
        b.iter(|| plant.run_into(black_box(&u), 10_000.0, &mut out));
    });
    g.finish();
}

criterion_group!(benches, step, batch);
criterion_main!(benches);
