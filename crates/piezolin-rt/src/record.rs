//! Every tick's record, carried off the real-time path by a wait-free SPSC ring (`rtrb`) to a
//! writer thread that collects the rows.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

/// One tick.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Row {
    pub index: u64,
    /// Deadline [ns, `CLOCK_MONOTONIC`].
    pub deadline_ns: u64,
    /// When the setpoint frame had been handed to the bus [ns]; 0 for skipped ticks.
    pub send_ns: u64,
    /// Reference [µm, or V in voltage mode]; for a skipped tick, the sample it should have sent;
    /// NaN during the safe-stop ramp.
    pub yr: f64,
    /// Voltage sent [V].
    pub u_v: f64,
    pub code: i16,
    /// The latest measured displacement [µm] when the tick closed (NaN if none yet).
    pub y_um: f64,
    /// The tick whose voltage that measurement answers (−1: none yet).
    pub y_tick: i64,
    /// `pipeline::flags` bits.
    pub flags: u8,
}

/// The real-time end: pushing never blocks or allocates; a full ring counts an overflow.
pub struct Recorder {
    producer: rtrb::Producer<Row>,
    overflow: u64,
}

impl Recorder {
    #[inline]
    pub fn push(&mut self, row: Row) {
        if self.producer.push(row).is_err() {
            self.overflow += 1;
        }
    }

    /// Rows lost because the ring was full (a failure to report, never silent).
    pub fn overflow(&self) -> u64 {
        self.overflow
    }
}

/// The writer end: a thread draining the ring into memory.
pub struct Writer {
    rows: Arc<Mutex<Vec<Row>>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl Writer {
    /// All rows so far, after draining what is in the ring; stops the writer thread.
    pub fn finish(mut self) -> Vec<Row> {
        self.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        std::mem::take(&mut *self.rows.lock().unwrap_or_else(std::sync::PoisonError::into_inner))
    }

    /// Rows collected so far.
    pub fn len(&self) -> usize {
        self.rows.lock().map_or(0, |r| r.len())
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A ring of `capacity` rows with its writer thread.
pub fn channel(capacity: usize) -> (Recorder, Writer) {
    let (producer, mut consumer) = rtrb::RingBuffer::<Row>::new(capacity);
    let rows = Arc::new(Mutex::new(Vec::with_capacity(capacity)));
    let stop = Arc::new(AtomicBool::new(false));
    let (r, s) = (rows.clone(), stop.clone());
    let thread = std::thread::Builder::new()
        .name("piezolin-record".into())
        .spawn(move || loop {
            let done = s.load(Ordering::Acquire);
            let n = consumer.slots();
            if n > 0 {
                if let Ok(chunk) = consumer.read_chunk(n) {
                    let mut guard = r.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
                    let (a, b) = chunk.as_slices();
                    guard.extend_from_slice(a);
                    guard.extend_from_slice(b);
                    drop(guard);
                    chunk.commit_all();
                }
            } else if done {
                break;
            } else {
                std::thread::sleep(Duration::from_millis(2));
            }
        })
        .expect("spawn the record writer");
    (Recorder { producer, overflow: 0 }, Writer { rows, stop, thread: Some(thread) })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_row_arrives_in_order() {
        let (mut rec, w) = channel(1024);
        for i in 0..100_000u64 {
            rec.push(Row { index: i, ..Row::default() });
            if i % 512 == 0 {
                std::thread::sleep(Duration::from_millis(3));
            }
        }
        let rows = w.finish();
        assert_eq!(rec.overflow(), 0);
        assert_eq!(rows.len(), 100_000);
        assert!(rows.iter().enumerate().all(|(i, r)| r.index == i as u64));
    }

    #[test]
    fn overflow_is_counted() {
        let (mut rec, w) = channel(16);
        for i in 0..100_000u64 {
            rec.push(Row { index: i, ..Row::default() });
        }
        let rows = w.finish();
        assert_eq!(rows.len() as u64 + rec.overflow(), 100_000);
        assert!(rec.overflow() > 0);
    }
}
