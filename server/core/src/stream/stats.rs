//! Per-headset latency statistics: a sliding window of the last samples of
//! each stage, summarised as p50/p95/p99 by nearest rank (the smallest sample
//! with at least p% of the window at or below it; Hyndman & Fan's type 1).
//! The window is fixed, so memory does not grow with a headset's uptime.

use std::collections::VecDeque;

/// Samples kept per stage: at 30 fps, the last ~34 s.
pub const DEFAULT_WINDOW: usize = 1024;

#[derive(Debug, Clone)]
pub struct LatencyWindow {
    capacity: usize,
    samples_us: VecDeque<u64>,
    total_samples: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Percentiles {
    pub p50_us: u64,
    pub p95_us: u64,
    pub p99_us: u64,
    pub max_us: u64,
    /// Samples the percentiles are drawn from (at most the window).
    pub samples: usize,
}

impl LatencyWindow {
    pub fn new(capacity: usize) -> Self {
        Self {
            capacity: capacity.max(1),
            samples_us: VecDeque::new(),
            total_samples: 0,
        }
    }

    pub fn record(&mut self, sample_us: u64) {
        if self.samples_us.len() == self.capacity {
            self.samples_us.pop_front();
        }
        self.samples_us.push_back(sample_us);
        self.total_samples += 1;
    }

    /// Samples recorded over the window's life.
    pub fn total_samples(&self) -> u64 {
        self.total_samples
    }

    /// `None` until a sample has been recorded.
    pub fn percentiles(&self) -> Option<Percentiles> {
        let mut sorted: Vec<u64> = self.samples_us.iter().copied().collect();
        sorted.sort_unstable();
        let n = sorted.len();
        let rank = |p: usize| -> u64 {
            // Nearest rank: ceil(p/100 · n), 1-based.
            let rank = (p * n).div_ceil(100).max(1);
            sorted.get(rank - 1).copied().unwrap_or_default()
        };
        let max_us = *sorted.last()?;
        Some(Percentiles {
            p50_us: rank(50),
            p95_us: rank(95),
            p99_us: rank(99),
            max_us,
            samples: n,
        })
    }
}

impl Default for LatencyWindow {
    fn default() -> Self {
        Self::new(DEFAULT_WINDOW)
    }
}

/// Latency over a whole run in fixed memory: an HDR histogram of 1 µs to one hour at three
/// significant digits (about 30 KiB however long the run), so a headset streaming for hours
/// reports its run's percentiles without keeping every sample. Below 2048 µs every value has its
/// own bucket, so the percentiles equal [`LatencyWindow`]'s nearest rank; above it they are within
/// 0.1% of it. The maximum is kept exactly; samples over an hour count as an hour.
#[derive(Debug, Clone)]
pub struct LatencyHistogram {
    /// `None` only if the crate refused the constant bounds below, which it does not; then the
    /// histogram records nothing rather than panic.
    histogram: Option<hdrhistogram::Histogram<u64>>,
    max_us: u64,
}

impl LatencyHistogram {
    const HIGHEST_US: u64 = 3_600_000_000;

    pub fn new() -> Self {
        Self {
            histogram: hdrhistogram::Histogram::new_with_bounds(1, Self::HIGHEST_US, 3).ok(),
            max_us: 0,
        }
    }

    pub fn record(&mut self, sample_us: u64) {
        if let Some(histogram) = &mut self.histogram {
            histogram.saturating_record(sample_us.min(Self::HIGHEST_US));
            self.max_us = self.max_us.max(sample_us);
        }
    }

    /// Samples recorded.
    pub fn total_samples(&self) -> u64 {
        self.histogram.as_ref().map_or(0, |h| h.len())
    }

    /// `None` until a sample has been recorded.
    pub fn percentiles(&self) -> Option<Percentiles> {
        let histogram = self.histogram.as_ref().filter(|h| !h.is_empty())?;
        let at = |q: f64| histogram.value_at_quantile(q).min(self.max_us);
        Some(Percentiles {
            p50_us: at(0.50),
            p95_us: at(0.95),
            p99_us: at(0.99),
            max_us: self.max_us,
            samples: usize::try_from(histogram.len()).unwrap_or(usize::MAX),
        })
    }
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self::new()
    }
}

/// The stages the server times for each frame of a headset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Stage {
    /// First byte to last byte of the frame's stream.
    Receive,
    /// Frame complete to pipeline start (waiting for the previous frame).
    Queue,
    /// The pipeline: decode, detect, pose, track.
    Pipeline,
    /// Pipeline end to update handed to QUIC.
    Reply,
    /// Frame complete to update handed to QUIC: the server's share.
    Server,
}

impl Stage {
    pub const ALL: [Stage; 5] = [
        Stage::Receive,
        Stage::Queue,
        Stage::Pipeline,
        Stage::Reply,
        Stage::Server,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Stage::Receive => "receive",
            Stage::Queue => "queue",
            Stage::Pipeline => "pipeline",
            Stage::Reply => "reply",
            Stage::Server => "server",
        }
    }
}

/// One processed frame's stage times, microseconds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FrameTimes {
    pub receive_us: u64,
    pub queue_us: u64,
    pub pipeline_us: u64,
    pub reply_us: u64,
}

/// Counters and latency windows of one headset.
#[derive(Debug, Clone, Default)]
pub struct HeadsetStats {
    /// Frames whose stream arrived complete and well-formed.
    pub frames_received: u64,
    /// Frames that went through the pipeline.
    pub frames_processed: u64,
    /// Frames dropped by latest wins.
    pub frames_dropped: u64,
    /// Frames refused: over the size limit, malformed, aborted or stalled.
    pub frames_refused: u64,
    /// Frames the pipeline failed on.
    pub frames_failed: u64,
    pub datagrams_received: u64,
    pub datagrams_malformed: u64,
    /// Updates that could not be handed to QUIC (connection gone, peer not
    /// reading its stream).
    pub updates_lost: u64,
    receive: LatencyWindow,
    queue: LatencyWindow,
    pipeline: LatencyWindow,
    reply: LatencyWindow,
    server: LatencyWindow,
}

impl HeadsetStats {
    pub fn record(&mut self, times: FrameTimes) {
        self.frames_processed += 1;
        self.receive.record(times.receive_us);
        self.queue.record(times.queue_us);
        self.pipeline.record(times.pipeline_us);
        self.reply.record(times.reply_us);
        self.server
            .record(times.queue_us + times.pipeline_us + times.reply_us);
    }

    pub fn percentiles(&self, stage: Stage) -> Option<Percentiles> {
        self.window(stage).percentiles()
    }

    fn window(&self, stage: Stage) -> &LatencyWindow {
        match stage {
            Stage::Receive => &self.receive,
            Stage::Queue => &self.queue,
            Stage::Pipeline => &self.pipeline,
            Stage::Reply => &self.reply,
            Stage::Server => &self.server,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(samples: &[u64], expected: (u64, u64, u64)) {
        let mut window = LatencyWindow::new(1000);
        samples.iter().for_each(|&s| window.record(s));
        let p = window.percentiles().unwrap();
        assert_eq!((p.p50_us, p.p95_us, p.p99_us), expected, "{samples:?}");
    }

    #[test]
    fn nearest_rank_percentiles() {
        check(&[7], (7, 7, 7));
        check(&[3, 1, 2, 4], (2, 4, 4));
        let hundred: Vec<u64> = (1..=100).rev().collect();
        check(&hundred, (50, 95, 99));
        let thousand: Vec<u64> = (1..=1000).collect();
        check(&thousand, (500, 950, 990));
    }

    #[test]
    fn window_forgets_old_samples_and_stays_bounded() {
        let mut window = LatencyWindow::new(4);
        for s in [1000, 1000, 1000, 1000, 1, 2, 3, 4] {
            window.record(s);
        }
        let p = window.percentiles().unwrap();
        assert_eq!((p.max_us, p.samples), (4, 4));
        assert_eq!(window.total_samples(), 8);
        assert!(LatencyWindow::new(4).percentiles().is_none());
    }

    #[test]
    fn the_histogram_agrees_with_the_window_to_a_tenth_of_a_percent() {
        // A deterministic spread from 1 µs to ~2 s, heavy-tailed like a latency.
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        let samples: Vec<u64> = (0..20_000)
            .map(|_| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let unit = (state >> 11) as f64 / (1u64 << 53) as f64;
                (2_000_000f64.powf(unit)) as u64
            })
            .collect();
        let mut window = LatencyWindow::new(samples.len());
        let mut histogram = LatencyHistogram::new();
        for &s in &samples {
            window.record(s);
            histogram.record(s);
        }
        let (w, h) = (
            window.percentiles().unwrap(),
            histogram.percentiles().unwrap(),
        );
        for (exact, binned) in [
            (w.p50_us, h.p50_us),
            (w.p95_us, h.p95_us),
            (w.p99_us, h.p99_us),
        ] {
            let error = exact.abs_diff(binned) as f64 / exact as f64;
            assert!(error <= 0.001, "exact {exact} µs, histogram {binned} µs");
        }
        assert_eq!((h.max_us, h.samples), (w.max_us, samples.len()));
    }

    #[test]
    fn small_latencies_in_the_histogram_are_exact_and_huge_ones_saturate() {
        let mut histogram = LatencyHistogram::new();
        (1..=1000).for_each(|s| histogram.record(s));
        let p = histogram.percentiles().unwrap();
        assert_eq!(
            (p.p50_us, p.p95_us, p.p99_us, p.max_us),
            (500, 950, 990, 1000)
        );
        histogram.record(u64::MAX);
        assert_eq!(histogram.percentiles().unwrap().max_us, u64::MAX);
        assert_eq!(histogram.total_samples(), 1001);
        assert!(LatencyHistogram::new().percentiles().is_none());
    }

    #[test]
    fn server_stage_is_queue_plus_pipeline_plus_reply() {
        let mut stats = HeadsetStats::default();
        stats.record(FrameTimes {
            receive_us: 5,
            queue_us: 10,
            pipeline_us: 100,
            reply_us: 1,
        });
        assert_eq!(stats.frames_processed, 1);
        assert_eq!(stats.percentiles(Stage::Server).unwrap().p50_us, 111);
    }
}
