//! What the host has asked of the device ([`HostCounts`]) and the bytes its tensors hold:
//! the counters a context keeps as it records.

use std::sync::atomic::{AtomicU64, Ordering};

/// What the host has asked of the device so far: the work a training step does on the CPU
/// besides recording (what a GPU waits on). [`GpuContext::host_counts`] reads them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct HostCounts {
    pub buffers_created: u64,
    pub bind_groups_created: u64,
    pub submits: u64,
    /// Host waits for the device to finish (read-backs and explicit waits).
    pub blocking_waits: u64,
    /// Host waits for work several steps old, where the host has recorded that far ahead of
    /// the device (flow control: the device stays busy with the steps after it).
    pub in_flight_waits: u64,
    pub dispatches: u64,
    /// Validation and out-of-memory error scopes pushed and popped (two per scoped call).
    pub error_scopes: u64,
}

impl HostCounts {
    /// The counts between `earlier` and `self`.
    pub fn since(&self, earlier: &HostCounts) -> HostCounts {
        HostCounts {
            buffers_created: self.buffers_created - earlier.buffers_created,
            bind_groups_created: self.bind_groups_created - earlier.bind_groups_created,
            submits: self.submits - earlier.submits,
            blocking_waits: self.blocking_waits - earlier.blocking_waits,
            in_flight_waits: self.in_flight_waits - earlier.in_flight_waits,
            dispatches: self.dispatches - earlier.dispatches,
            error_scopes: self.error_scopes - earlier.error_scopes,
        }
    }
}

#[derive(Default)]
pub(crate) struct Counters {
    pub buffers: AtomicU64,
    pub bind_groups: AtomicU64,
    pub submits: AtomicU64,
    pub waits: AtomicU64,
    pub in_flight_waits: AtomicU64,
    pub dispatches: AtomicU64,
    pub scopes: AtomicU64,
}

impl Counters {
    pub fn add(c: &AtomicU64) {
        c.fetch_add(1, Ordering::Relaxed);
    }
}

/// Bytes held by live [`super::GpuTensor`]s, and the most held at once: the device memory a
/// run takes for its own data (parameters, gradients, moments, batches, masks), without the
/// driver's overhead, shaders and short-lived staging buffers.
#[derive(Default)]
pub(crate) struct TensorMemory {
    pub(super) live: AtomicU64,
    pub(super) peak: AtomicU64,
}

impl TensorMemory {
    pub fn hold(&self, bytes: u64) {
        let now = self.live.fetch_add(bytes, Ordering::Relaxed) + bytes;
        self.peak.fetch_max(now, Ordering::Relaxed);
    }

    pub fn release(&self, bytes: u64) {
        self.live.fetch_sub(bytes, Ordering::Relaxed);
    }
}
