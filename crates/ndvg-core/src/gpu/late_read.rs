//! Small read-backs the host takes later, without waiting: a step copies a few words (a
//! count, an overflow flag) into one of a ring of staging buffers, asks for it to be mapped
//! once its submission is queued, and a later step polls the device without blocking and
//! takes whatever has arrived, oldest first. What the GPU flags this step, the host handles
//! a step or two later, and no step waits for it. Where the host has recorded as many steps
//! ahead of the device as there are staging buffers, the next record waits for the oldest
//! (flow control: the device is still busy with the steps after it), so every copy arrives
//! and the host never runs unboundedly ahead.

use std::sync::{Arc, Mutex};

use super::{GpuContext, GpuTensor};
use crate::{NdvgError, Result};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum State {
    Free,
    /// The copy is recorded; the mapping is asked for after the submission is queued.
    Recorded,
    /// Mapping asked for; the callback sets `Ready`.
    Mapping,
    Ready,
    Failed,
}

struct Slot {
    buffer: wgpu::Buffer,
    state: Arc<Mutex<State>>,
    /// Order in which the slot was recorded (results come back oldest first).
    ticket: u64,
    /// The submission that holds the copy.
    submission: Option<wgpu::SubmissionIndex>,
}

pub struct LateRead {
    label: String,
    words: usize,
    slots: Vec<Slot>,
    tickets: u64,
    /// Copies that arrived while the host waited for a free buffer, not yet taken.
    arrived: Vec<(u64, Vec<u32>)>,
}

fn state(s: &Arc<Mutex<State>>) -> std::sync::MutexGuard<'_, State> {
    s.lock().unwrap_or_else(|e| e.into_inner())
}

impl LateRead {
    /// `depth` staging buffers of `words` u32 each: a record finds no free one only when
    /// `depth` earlier ones are still on their way.
    pub fn new(ctx: &GpuContext, label: &str, words: usize, depth: usize) -> Self {
        let size = (words.max(1) as u64 * 4).next_multiple_of(wgpu::COPY_BUFFER_ALIGNMENT);
        let slots = (0..depth.max(1))
            .map(|_| {
                super::counters::Counters::add(&ctx.counters.buffers);
                let buffer = ctx.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some(label),
                    size,
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                });
                Slot {
                    buffer,
                    state: Arc::new(Mutex::new(State::Free)),
                    ticket: 0,
                    submission: None,
                }
            })
            .collect();
        Self {
            label: label.to_string(),
            words,
            slots,
            tickets: 0,
            arrived: Vec::new(),
        }
    }

    /// Records a copy of `words` u32 of `src` from word `first`. Where every staging buffer
    /// is still in flight, first waits for the oldest copy's submission.
    pub fn record(
        &mut self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        src: &GpuTensor,
        first: usize,
    ) -> Result<()> {
        if first + self.words > src.len {
            return Err(NdvgError::invalid(
                &self.label,
                format!(
                    "words {first}..{} of '{}' ({} words)",
                    first + self.words,
                    src.label,
                    src.len
                ),
            ));
        }
        if !self.slots.iter().any(|s| *state(&s.state) == State::Free) {
            let oldest = self
                .slots
                .iter()
                .filter(|s| *state(&s.state) == State::Mapping)
                .min_by_key(|s| s.ticket)
                .and_then(|s| s.submission.clone());
            let index = oldest.ok_or_else(|| NdvgError::invalid(&self.label, "every staging buffer is recorded but none submitted (LateRead::submitted after each flush)"))?;
            ctx.wait_for_submission(index)?;
            self.collect()?;
        }
        let Some(slot) = self
            .slots
            .iter_mut()
            .find(|s| *state(&s.state) == State::Free)
        else {
            return Err(NdvgError::invalid(
                &self.label,
                "no staging buffer came free after its submission finished",
            ));
        };
        enc.copy_buffer_to_buffer(
            &src.buffer,
            first as u64 * 4,
            &slot.buffer,
            0,
            Some(self.words as u64 * 4),
        );
        *state(&slot.state) = State::Recorded;
        self.tickets += 1;
        slot.ticket = self.tickets;
        Ok(())
    }

    /// Asks for the recorded copies to be mapped: call once the encoder that holds them is
    /// flushed to the queue (a buffer may not be mapped while a submission still uses it).
    pub fn submitted(&mut self, ctx: &GpuContext) {
        let index = ctx.last_submission();
        for slot in &mut self.slots {
            if *state(&slot.state) != State::Recorded {
                continue;
            }
            slot.submission = index.clone();
            *state(&slot.state) = State::Mapping;
            let flag = slot.state.clone();
            slot.buffer
                .slice(..)
                .map_async(wgpu::MapMode::Read, move |r| {
                    *state(&flag) = if r.is_ok() {
                        State::Ready
                    } else {
                        State::Failed
                    };
                });
        }
    }

    /// Polls the device without blocking and returns the copies that have arrived, oldest
    /// first; their staging buffers are free again.
    pub fn take(&mut self, ctx: &GpuContext) -> Result<Vec<Vec<u32>>> {
        ctx.device
            .poll(wgpu::PollType::Poll)
            .map_err(|e| NdvgError::Readback {
                label: self.label.clone(),
                message: e.to_string(),
            })?;
        self.collect()?;
        let mut arrived = std::mem::take(&mut self.arrived);
        arrived.sort_by_key(|(ticket, _)| *ticket);
        Ok(arrived.into_iter().map(|(_, words)| words).collect())
    }

    /// Moves the mapped copies into `arrived` and frees their staging buffers.
    fn collect(&mut self) -> Result<()> {
        for slot in self
            .slots
            .iter_mut()
            .filter(|s| matches!(*state(&s.state), State::Ready | State::Failed))
        {
            let failed = *state(&slot.state) == State::Failed;
            *state(&slot.state) = State::Free;
            if failed {
                return Err(NdvgError::Readback {
                    label: self.label.clone(),
                    message: "mapping a staging buffer failed".into(),
                });
            }
            let view =
                slot.buffer
                    .slice(..)
                    .get_mapped_range()
                    .map_err(|e| NdvgError::Readback {
                        label: self.label.clone(),
                        message: e.to_string(),
                    })?;
            self.arrived.push((
                slot.ticket,
                bytemuck::cast_slice::<u8, u32>(&view[..self.words * 4]).to_vec(),
            ));
            drop(view);
            slot.buffer.unmap();
        }
        Ok(())
    }
}
