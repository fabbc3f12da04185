//! Identification time on the paper's record: 80 V sine at 0.1 Hz, 3 periods at 1 kHz
//! (30 000 samples), 10 nm RMS noise. Goal: under 1 s.
//! Run: `cargo bench -p piezolin-bench --bench identify`.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use piezolin_bench::{gaussian, sine};
use piezolin_core::{identify, BoucWen, BoucWenParams, IdentifyOptions};

fn bench(c: &mut Criterion) {
    let u = sine(80.0, 0.1, 1000.0, 30_000);
    let mut m = BoucWen::new(BoucWenParams::PAPER).unwrap();
    let noise = gaussian(11, u.len());
    let y: Vec<f64> = u.iter().zip(&noise).map(|(&x, e)| m.step(x) + 0.010 * e).collect();
    let mut g = c.benchmark_group("identify");
    g.throughput(Throughput::Elements(u.len() as u64));
    g.sample_size(10);
    g.bench_function("paper_30k_n1", |b| {
        b.iter(|| identify(black_box(&u), black_box(&y), &IdentifyOptions::default()).unwrap());
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
