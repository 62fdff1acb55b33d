//! Node statistics (rates, latencies, drops, status) and their `DiagnosticArray` form.

use std::collections::{BTreeMap, VecDeque};

use crate::msgs::{DiagnosticArray, DiagnosticStatus, Header, KeyValue};

/// Diagnostic level OK.
pub const LEVEL_OK: u8 = 0;
/// Diagnostic level WARN.
pub const LEVEL_WARN: u8 = 1;
/// Diagnostic level ERROR.
pub const LEVEL_ERROR: u8 = 2;

/// Logs the `count`-th occurrence of a problem if it is one of the first five or a multiple
/// of 100, so a flood of bad input cannot flood the log (every one is still counted).
pub fn log_limited(count: u64, what: &str, err: &dyn std::fmt::Display) {
    if count <= 5 || count.is_multiple_of(100) {
        tracing::warn!("{what} (#{count}): {err}");
    }
}

/// The last `capacity` samples of a latency, milliseconds.
#[derive(Debug, Clone)]
pub struct Latency {
    samples: VecDeque<f64>,
    capacity: usize,
}

impl Latency {
    /// A window of `capacity` samples.
    pub fn new(capacity: usize) -> Self {
        Self {
            samples: VecDeque::with_capacity(capacity),
            capacity: capacity.max(1),
        }
    }

    /// Adds one sample.
    pub fn push(&mut self, ms: f64) {
        if !ms.is_finite() {
            return;
        }
        if self.samples.len() == self.capacity {
            self.samples.pop_front();
        }
        self.samples.push_back(ms);
    }

    /// The `q` quantile (0..=1) of the window, nearest rank.
    pub fn quantile(&self, q: f64) -> Option<f64> {
        if self.samples.is_empty() {
            return None;
        }
        let mut v: Vec<f64> = self.samples.iter().copied().collect();
        v.sort_by(f64::total_cmp);
        let rank = ((q.clamp(0.0, 1.0) * v.len() as f64).ceil() as usize).clamp(1, v.len());
        Some(v[rank - 1])
    }
}

/// Counts gaps in the DDS sequence numbers of each publisher: messages a best-effort
/// subscription never saw.
#[derive(Debug, Clone, Default)]
pub struct GapCounter {
    last: BTreeMap<[u8; 16], i64>,
    /// Messages missing so far.
    pub missing: u64,
}

impl GapCounter {
    /// Records a message with `sequence_number` from `publisher`.
    pub fn observe(&mut self, publisher: [u8; 16], sequence_number: i64) {
        if let Some(prev) = self.last.insert(publisher, sequence_number)
            && sequence_number > prev + 1
        {
            self.missing += (sequence_number - prev - 1) as u64;
        }
    }
}

/// Everything a node reports on `/edam/status`.
#[derive(Debug, Clone)]
pub struct NodeStats {
    name: String,
    counters: BTreeMap<&'static str, u64>,
    latencies: BTreeMap<&'static str, Latency>,
    values: BTreeMap<&'static str, String>,
    level: u8,
    message: String,
    window_start_s: f64,
    window_counts: BTreeMap<&'static str, u64>,
    rates_hz: BTreeMap<&'static str, f64>,
    declared: Vec<&'static str>,
}

impl NodeStats {
    /// Statistics of node `name`.
    pub fn new(name: &str) -> Self {
        Self {
            name: name.to_string(),
            counters: BTreeMap::new(),
            latencies: BTreeMap::new(),
            values: BTreeMap::new(),
            level: LEVEL_OK,
            message: "starting".into(),
            window_start_s: f64::NAN,
            window_counts: BTreeMap::new(),
            rates_hz: BTreeMap::new(),
            declared: Vec::new(),
        }
    }

    /// Declares the node's counters: each is published (as 0) from the first status on, so
    /// a reader can tell "none yet" from "no such counter", and, in debug builds, adding to a
    /// counter that was not declared is a bug caught by the tests (a typo would otherwise
    /// publish a counter nobody reads and leave the one they read at 0).
    pub fn declare(&mut self, keys: &[&'static str]) {
        for &k in keys {
            self.counters.entry(k).or_default();
            self.declared.push(k);
        }
    }

    /// Adds to a counter and logs `what` with `err`, rate-limited ([`log_limited`]): the one
    /// way the nodes count and report a dropped message.
    pub fn error(&mut self, key: &'static str, what: &str, err: &dyn std::fmt::Display) {
        self.add(key, 1);
        log_limited(self.count(key), what, err);
    }

    /// Adds `n` to counter `key` (also counted for its rate).
    pub fn add(&mut self, key: &'static str, n: u64) {
        debug_assert!(
            self.declared.is_empty() || self.declared.contains(&key),
            "{}: counter {key} was not declared",
            self.name
        );
        *self.counters.entry(key).or_default() += n;
        *self.window_counts.entry(key).or_default() += n;
    }

    /// A counter's value.
    pub fn count(&self, key: &str) -> u64 {
        self.counters.get(key).copied().unwrap_or(0)
    }

    /// Adds a latency sample, milliseconds.
    pub fn latency(&mut self, key: &'static str, ms: f64) {
        self.latencies
            .entry(key)
            .or_insert_with(|| Latency::new(1000))
            .push(ms);
    }

    /// A latency quantile, milliseconds.
    pub fn latency_quantile(&self, key: &str, q: f64) -> Option<f64> {
        self.latencies.get(key).and_then(|l| l.quantile(q))
    }

    /// Sets a free-form value.
    pub fn set(&mut self, key: &'static str, value: impl ToString) {
        self.values.insert(key, value.to_string());
    }

    /// Sets the overall level and message.
    pub fn status(&mut self, level: u8, message: impl Into<String>) {
        self.level = level;
        self.message = message.into();
    }

    /// Closes a rate window at `now_s` (monotonic seconds) and recomputes the rates.
    pub fn update_rates(&mut self, now_s: f64) {
        if self.window_start_s.is_finite() {
            let dt = now_s - self.window_start_s;
            if dt > 0.0 {
                for (k, n) in &self.window_counts {
                    self.rates_hz.insert(k, *n as f64 / dt);
                }
                for k in self.counters.keys() {
                    if !self.window_counts.contains_key(k) {
                        self.rates_hz.insert(k, 0.0);
                    }
                }
            }
        }
        self.window_counts.clear();
        self.window_start_s = now_s;
    }

    /// One line for the log.
    pub fn summary(&self) -> String {
        let mut parts: Vec<String> = self
            .counters
            .iter()
            .map(|(k, v)| format!("{k}={v}"))
            .collect();
        for (k, l) in &self.latencies {
            if let (Some(p50), Some(p99)) = (l.quantile(0.5), l.quantile(0.99)) {
                parts.push(format!("{k}_ms p50={p50:.1} p99={p99:.1}"));
            }
        }
        format!("{}: {} ({})", self.name, self.message, parts.join(", "))
    }

    /// The `DiagnosticArray` to publish.
    pub fn to_message(&self, header: Header) -> DiagnosticArray {
        let mut values = Vec::new();
        for (k, v) in &self.counters {
            values.push(KeyValue {
                key: (*k).to_string(),
                value: v.to_string(),
            });
        }
        for (k, r) in &self.rates_hz {
            values.push(KeyValue {
                key: format!("{k}_rate_hz"),
                value: format!("{r:.2}"),
            });
        }
        for (k, l) in &self.latencies {
            for (q, name) in [(0.5, "p50"), (0.99, "p99")] {
                if let Some(v) = l.quantile(q) {
                    values.push(KeyValue {
                        key: format!("{k}_ms_{name}"),
                        value: format!("{v:.3}"),
                    });
                }
            }
        }
        for (k, v) in &self.values {
            values.push(KeyValue {
                key: (*k).to_string(),
                value: v.clone(),
            });
        }
        DiagnosticArray {
            header,
            status: vec![DiagnosticStatus {
                level: self.level,
                name: format!("edam/{}", self.name),
                message: self.message.clone(),
                hardware_id: String::new(),
                values,
            }],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every counter literal a node's source adds to is declared by it: the debug check in
    /// [`NodeStats::add`] catches only the paths a test runs, this catches the rest.
    #[test]
    fn every_counter_a_node_adds_to_is_declared() {
        let depth = crate::ros::depth_core::COUNTERS;
        let nodes: [(&str, &str, &[&str]); 4] = [
            ("depth_core.rs", include_str!("depth_core.rs"), depth),
            ("depth_node.rs", include_str!("depth_node.rs"), depth),
            (
                "tracker_node.rs",
                include_str!("tracker_node.rs"),
                crate::ros::tracker_node::COUNTERS,
            ),
            (
                "fusion_node.rs",
                include_str!("fusion_node.rs"),
                crate::ros::fusion_node::COUNTERS,
            ),
        ];
        for (file, source, declared) in nodes {
            let mut found = 0;
            // `stats.add("k"`, `stats.error("k"` (also split over lines by rustfmt, hence
            // from the dot) and `accept(&mut stats, "k"`, where undecodable input is counted.
            let calls = [".add(\"", ".error(\"", "accept(&mut "];
            for call in calls {
                for (at, _) in source.match_indices(call) {
                    let rest = &source[at + call.len()..];
                    let rest = if call.starts_with("accept") {
                        // The counter is the second argument; a variable is not checked here.
                        let second = rest[rest.find(',').expect("arguments") + 1..].trim_start();
                        match second.strip_prefix('"') {
                            Some(r) => r,
                            None => continue,
                        }
                    } else {
                        rest
                    };
                    let key = &rest[..rest.find('"').expect("closing quote")];
                    assert!(
                        declared.contains(&key),
                        "{file}: counter {key} is not declared"
                    );
                    found += 1;
                }
            }
            assert!(found >= 5, "{file}: only {found} counter calls found");
        }
    }

    #[test]
    #[cfg(debug_assertions)]
    #[should_panic(expected = "not declared")]
    fn adding_to_an_undeclared_counter_panics_in_debug_builds() {
        let mut s = NodeStats::new("test");
        s.declare(&["known"]);
        s.add("known", 1);
        s.add("typo", 1);
    }

    #[test]
    fn quantiles_and_gaps() {
        let mut l = Latency::new(100);
        for i in 1..=100 {
            l.push(i as f64);
        }
        assert_eq!(l.quantile(0.5), Some(50.0));
        assert_eq!(l.quantile(0.99), Some(99.0));
        l.push(f64::NAN);
        assert_eq!(l.quantile(1.0), Some(100.0));
        let mut g = GapCounter::default();
        for s in [1, 2, 5, 6, 10] {
            g.observe([0; 16], s);
        }
        g.observe([1; 16], 100);
        assert_eq!(g.missing, 2 + 3);
    }

    #[test]
    fn message_carries_counters_rates_and_latencies() {
        let mut s = NodeStats::new("tracker");
        s.update_rates(0.0);
        s.add("frames", 30);
        s.latency("image_to_pose", 4.0);
        s.update_rates(1.0);
        s.status(LEVEL_WARN, "degraded");
        let m = s.to_message(Header::default());
        let v = &m.status[0].values;
        let get = |k: &str| v.iter().find(|kv| kv.key == k).map(|kv| kv.value.clone());
        assert_eq!(get("frames").as_deref(), Some("30"));
        assert_eq!(get("frames_rate_hz").as_deref(), Some("30.00"));
        assert_eq!(get("image_to_pose_ms_p99").as_deref(), Some("4.000"));
        assert_eq!(m.status[0].level, LEVEL_WARN);
    }
}
