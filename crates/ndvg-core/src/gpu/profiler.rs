use std::sync::Mutex;

use super::context::GpuContext;
use crate::error::{NdvgError, Result};

/// GPU time of one recorded dispatch.
#[derive(Clone, Debug)]
pub struct KernelTiming {
    pub kernel: String,
    /// The part of the model it was recorded for (`GpuContext::in_module`; empty outside any).
    pub module: String,
    pub nanos: f64,
}

/// Timestamp queries around each compute pass. Two queries per dispatch; once the set is
/// full further dispatches go untimed (with one warning).
pub(crate) struct Profiler {
    queries: wgpu::QuerySet,
    capacity: u32,
    labels: Mutex<Vec<(String, &'static str)>>,
}

impl Profiler {
    pub(crate) fn new(ctx: &GpuContext, max_dispatches: u32) -> Self {
        let capacity = max_dispatches.clamp(1, 2048);
        let queries = ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some("kernel timestamps"),
            ty: wgpu::QueryType::Timestamp,
            count: capacity * 2,
        });
        Self {
            queries,
            capacity,
            labels: Mutex::new(Vec::new()),
        }
    }

    pub(crate) fn next_writes(
        &self,
        name: &str,
        module: &'static str,
    ) -> Option<wgpu::ComputePassTimestampWrites<'_>> {
        let mut labels = self.labels.lock().ok()?;
        let i = labels.len() as u32;
        if i >= self.capacity {
            if i == self.capacity {
                log::warn!(
                    "profiler full after {} dispatches; later ones are untimed",
                    self.capacity
                );
                labels.push((String::new(), ""));
            }
            return None;
        }
        labels.push((name.to_string(), module));
        Some(wgpu::ComputePassTimestampWrites {
            query_set: &self.queries,
            beginning_of_pass_write_index: Some(2 * i),
            end_of_pass_write_index: Some(2 * i + 1),
        })
    }

    pub(crate) fn finish(self, ctx: &GpuContext) -> Result<Vec<KernelTiming>> {
        let labels = self.labels.into_inner().unwrap_or_default();
        let n = (labels.len() as u32).min(self.capacity);
        if n == 0 {
            return Ok(Vec::new());
        }
        let bytes = n as u64 * 2 * 8;
        let resolve = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("timestamp resolve"),
            size: bytes,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let mut enc = ctx.encoder("timestamp resolve");
        enc.resolve_query_set(&self.queries, 0..2 * n, &resolve, 0);
        ctx.submit("timestamp resolve", enc)?;
        let raw: Vec<u64> = super::tensor::read_buffer::<u64>(ctx, &resolve, bytes, "timestamps")?;
        let period = ctx.queue.get_timestamp_period() as f64;
        let timings = labels
            .into_iter()
            .take(n as usize)
            .enumerate()
            .map(|(i, (kernel, module))| {
                let (a, b) = (raw[2 * i], raw[2 * i + 1]);
                KernelTiming {
                    kernel,
                    module: module.to_string(),
                    nanos: b.saturating_sub(a) as f64 * period,
                }
            })
            .collect();
        if raw.is_empty() {
            return Err(NdvgError::Readback {
                label: "timestamps".into(),
                message: "empty".into(),
            });
        }
        Ok(timings)
    }
}
