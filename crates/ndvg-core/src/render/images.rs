//! A rendered view's channels as 8-bit images a person can look at: the mappings `render`'s
//! files and the viewer share, so both show the same picture.

use super::RenderedView;

/// [0, 1] (clamped) to 0..=255.
pub fn unit_to_u8(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// Which channel of a view an image shows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Channel {
    Rgb,
    /// Depth from the near plane (black) to the far plane (white).
    Depth,
    /// 1 / depth: the far plane black, the near plane white.
    Disparity,
    /// Accumulated opacity: empty black, opaque white.
    Opacity,
    /// Expected deformation magnitude (sum of w |dx|), white at `motion_peak`.
    Motion,
}

impl Channel {
    pub const ALL: [Channel; 5] = [
        Channel::Rgb,
        Channel::Depth,
        Channel::Disparity,
        Channel::Opacity,
        Channel::Motion,
    ];

    pub fn name(&self) -> &'static str {
        match self {
            Channel::Rgb => "RGB",
            Channel::Depth => "depth",
            Channel::Disparity => "disparity",
            Channel::Opacity => "opacity",
            Channel::Motion => "deformation",
        }
    }
}

/// How the scalar channels are scaled.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ChannelScale {
    pub near: f32,
    pub far: f32,
    /// Motion shown as white; `None`: the view's own largest.
    pub motion_peak: Option<f32>,
}

/// Disparity in [0, 1]: 1 / depth between 1 / far (0) and 1 / near (1).
pub fn disparity_unit(depth: f32, near: f32, far: f32) -> f32 {
    let (lo, hi) = (1.0 / far, 1.0 / near);
    ((1.0 / depth.max(1e-6) - lo) / (hi - lo)).clamp(0.0, 1.0)
}

impl RenderedView {
    /// One value per pixel (gray) for the scalar channels, three for RGB.
    pub fn channel_u8(&self, channel: Channel, scale: &ChannelScale) -> Vec<u8> {
        match channel {
            Channel::Rgb => self.rgb.iter().map(|&v| unit_to_u8(v)).collect(),
            Channel::Depth => self
                .depth
                .iter()
                .map(|&d| unit_to_u8((d - scale.near) / (scale.far - scale.near)))
                .collect(),
            Channel::Disparity => self
                .depth
                .iter()
                .map(|&d| unit_to_u8(disparity_unit(d, scale.near, scale.far)))
                .collect(),
            Channel::Opacity => self.opacity.iter().map(|&a| unit_to_u8(a)).collect(),
            Channel::Motion => {
                let peak = scale
                    .motion_peak
                    .unwrap_or_else(|| self.motion.iter().copied().fold(0.0, f32::max))
                    .max(1e-12);
                self.motion.iter().map(|&m| unit_to_u8(m / peak)).collect()
            }
        }
    }

    /// The channel as RGBA8 (gray channels repeated), for display.
    pub fn channel_rgba(&self, channel: Channel, scale: &ChannelScale) -> Vec<u8> {
        let values = self.channel_u8(channel, scale);
        match channel {
            Channel::Rgb => values
                .chunks_exact(3)
                .flat_map(|c| [c[0], c[1], c[2], 255])
                .collect(),
            _ => values.iter().flat_map(|&g| [g, g, g, 255]).collect(),
        }
    }
}
