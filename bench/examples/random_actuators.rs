//! Each family identified from a calibration record of random actuators, and how well its
//! model compensates a 1 Hz, 60 µm sine on the same plant (offline, with preview):
//! `cargo run --release -p piezolin-bench --example random_actuators -- [SEEDS] [HOLD_S] [RATE_HZ]`
//! (default: seeds 0..20, 20 s holds, 10 kHz). Prints one row per seed.

use std::time::Instant;

use piezolin_core::{HysteresisFamily, HysteresisParams};
use piezolin_sim::offline::{calibration_options, calibration_record, family, identify_calibration, track_sine};
use piezolin_sim::RandomActuator;

fn main() {
    let mut args = std::env::args().skip(1);
    let seeds: usize = args.next().map_or(20, |s| s.parse().expect("seeds"));
    let hold_s: f64 = args.next().map_or(20.0, |s| s.parse().expect("hold_s"));
    let fs: f64 = args.next().map_or(10_000.0, |s| s.parse().expect("rate_hz"));
    let amplitude_v = 80.0;
    let gen = RandomActuator { rate_hz: fs, ..RandomActuator::default() };
    let families = [
        ("BW", family(HysteresisFamily::BoucWen, false)),
        ("BW+map", family(HysteresisFamily::BoucWen, true)),
        ("GBW+map", family(HysteresisFamily::GeneralizedBoucWen, true)),
        ("PI+map", family(HysteresisFamily::PrandtlIshlinskii, true)),
    ];
    println!("seed kind  td[smp] lag[ms] | fitted td, lag | per family: max error % p-p (margin µm/V, time s)");
    for seed in 0..seeds as u64 {
        let plant = gen.params(seed);
        let kind = match plant.model {
            HysteresisParams::GeneralizedBoucWen(_) => "GBW",
            _ => "PI",
        };
        let (u, y) = calibration_record(&plant, fs, amplitude_v, hold_s).expect("a valid plant");
        let mut row = format!("{seed:4} {kind:4} {:6.2} {:6.3} |", plant.dead_time_s * fs, plant.lag_tau_s * 1e3);
        let mut fitted = String::new();
        for (name, fam) in families {
            let opts = calibration_options(fs, hold_s, fam, true);
            let t = Instant::now();
            let result = identify_calibration(&u, &y, &opts);
            let secs = t.elapsed().as_secs_f64();
            match result {
                Ok(fit) => {
                    if fitted.is_empty() {
                        fitted = format!(
                            " {:5.2} {:6.3} |",
                            fit.model.dead_time_s * fs,
                            fit.model.lag_tau_s.unwrap_or(0.0) * 1e3
                        );
                    }
                    match track_sine(&plant, &fit.model, fit.fit.offset, fs, 60.0, 1.0, 5, (-amplitude_v, amplitude_v))
                    {
                        Ok(t) => {
                            row += &format!(
                                " {name} {:.3} ({:.3}, {secs:.1}){}",
                                t.max_error_percent,
                                fit.fit.margin_um_per_v,
                                if t.clipped > 0 { " clipped" } else { "" }
                            )
                        }
                        Err(e) => row += &format!(" {name} refused: {e}"),
                    }
                }
                Err(e) => row += &format!(" {name} error: {e}"),
            }
        }
        println!("{row}{fitted}");
    }
}
