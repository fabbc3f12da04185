//! Per-sample cost of the model and the compensator, each beside the forward-Euler baseline,
//! measured in one run. Run: `cargo bench -p piezolin-bench --bench core`.
//!
//! The `families` group measures each hysteresis family's model step and its complete
//! compensator (19 creep modes of the default plant, 1 ms lag, 800 Hz mode with ZVD, 10 kHz)
//! beside today's complete compensator (the paper's Bouc-Wen) in the same run:
//! `cargo bench -p piezolin-bench --bench core -- families`.
//!
//! Inputs are the paper's 80 V / 80 µm sine at 1 Hz sampled at 1 kHz: realistic per-sample
//! voltage steps with reversals. Each iteration processes a block of samples and throughput is
//! set per sample, so criterion's time per element is the cost of one step.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use piezolin_bench::sine;
use piezolin_core::{
    BendingMode, BoucWen, BoucWenParams, Compensator, CreepMode, GeneralizedBoucWenParams, Hysteresis,
    HysteresisParams, InputMap, Model, ModelCompensator, ModelParams, Play, PrandtlIshlinskiiParams, PrefilterOptions,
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

/// The families measured, each with its input map (or none) and dead time [s].
fn families() -> Vec<(&'static str, HysteresisParams, Option<InputMap>, f64)> {
    let map = Some(InputMap { c2_per_v: 3e-4, c3_per_v2: 8e-6 });
    let gbw =
        GeneralizedBoucWenParams { dp: 1.6, alpha: 0.6, beta: [0.006, 0.008, 0.0015, -0.001, 0.0008, -0.0005, 0.0012] };
    // Plays every `step` V from 2 V; 24 is what identification fits (`DEFAULT_PLAYS`).
    let plays = |n: u32, step: f64| PrandtlIshlinskiiParams {
        p0_um_per_v: 1.0,
        plays: (0..n)
            .map(|j| {
                let r = 2.0 + step * f64::from(j);
                Play { r_up_v: 1.1 * r, r_down_v: 0.9 * r, weight_um_per_v: 0.3 * step / 6.0 * (-r / 30.0).exp() }
            })
            .collect(),
    };
    vec![
        ("paper_bouc_wen", BoucWenParams::PAPER.into(), None, 0.0),
        ("paper_bouc_wen_map", BoucWenParams::PAPER.into(), map, 0.0),
        ("generalized_bouc_wen", gbw.into(), None, 0.0),
        ("generalized_bouc_wen_map", gbw.into(), map, 0.0),
        ("generalized_bouc_wen_map_dead_time", gbw.into(), map, 1.5e-4),
        ("prandtl_ishlinskii_12", plays(12, 6.0).into(), None, 0.0),
        ("prandtl_ishlinskii_12_map", plays(12, 6.0).into(), map, 0.0),
        ("prandtl_ishlinskii_24_map", plays(24, 3.0).into(), map, 0.0),
    ]
}

/// The default plant's cantilever (19 creep modes, 1 ms lag) with an 800 Hz mode and the
/// hysteresis given, at 10 kHz.
fn complete(hysteresis: HysteresisParams, input_map: Option<InputMap>, dead_time_s: f64) -> Model {
    let params = ModelParams {
        hysteresis,
        input_map,
        dead_time_s,
        bending: Some(BendingMode { freq_hz: 800.0, damping: 0.02 }),
        voltage_range_v: (-100.0, 100.0),
        ..PlantParams::default().cantilever()
    };
    Model::new(params, 10_000.0).expect("valid model")
}

fn families_group(c: &mut Criterion) {
    let u = sine(80.0, 1.0, 1000.0, BLOCK);
    let yr = sine(60.0, 1.0, 10_000.0, BLOCK);
    let mut g = c.benchmark_group("families");
    g.throughput(Throughput::Elements(BLOCK as u64));
    // Today's complete compensator and model step, measured in the same run.
    g.bench_function("model_step/today_bouc_wen", |b| {
        let mut m = paper();
        b.iter(|| {
            for &x in &u {
                black_box(m.step(black_box(x)));
            }
        });
    });
    g.bench_function("complete_compensator/today", |b| {
        let model = complete(BoucWenParams::PAPER.into(), None, 0.0);
        let mut comp = ModelCompensator::new(&model, -100.0, 100.0, PrefilterOptions::default()).unwrap();
        b.iter(|| {
            for &r in &yr {
                black_box(comp.step(black_box(r)));
            }
        });
    });
    for (name, hysteresis, map, dead_time_s) in families() {
        g.bench_function(format!("model_step/{name}"), |b| {
            let mut h = Hysteresis::new(&hysteresis, map, (-100.0, 100.0)).unwrap();
            b.iter(|| {
                for &x in &u {
                    black_box(h.step(black_box(x)));
                }
            });
        });
        g.bench_function(format!("complete_compensator/{name}"), |b| {
            let model = complete(hysteresis.clone(), map, dead_time_s);
            let mut comp = ModelCompensator::new(&model, -100.0, 100.0, PrefilterOptions::default()).unwrap();
            let mut check = comp.clone();
            for &r in &yr {
                check.step(r);
            }
            assert_eq!(check.clipped(), 0, "{name}: the reference is within reach");
            b.iter(|| {
                for &r in &yr {
                    black_box(comp.step(black_box(r)));
                }
            });
        });
    }
    g.finish();
}

criterion_group!(benches, step, batch, families_group);
criterion_main!(benches);
