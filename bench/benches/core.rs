//! Per-sample cost of the model and the compensator, each beside the forward-Euler baseline,
//! measured in one run. Run: `cargo bench -p piezolin-bench --bench core`.
//!
//! Inputs are the paper's 80 V / 80 µm sine at 1 Hz sampled at 1 kHz: realistic per-sample
//! voltage steps with reversals. Each iteration processes a block of samples and throughput is
//! set per sample, so criterion's time per element is the cost of one step.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use piezolin_bench::sine;
use piezolin_core::{BoucWen, BoucWenParams, Compensator};
use piezolin_sim::{Plant, PlantParams};

const BLOCK: usize = 1000;
const BATCH: usize = 1_000_000;

fn paper() -> BoucWen {
    BoucWen::new(BoucWenParams::PAPER).expect("paper parameters are valid")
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
