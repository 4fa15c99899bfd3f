//! PNG decoding to straight RGBA floats, area downscaling, white-background compositing.

use std::path::Path;

use super::error::DataError;

/// A decoded image as straight (non-premultiplied) RGBA in [0, 1].
pub(crate) struct Rgba {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

pub(crate) fn decode(path: &Path) -> Result<Rgba, DataError> {
    let img = image::ImageReader::open(path)
        .map_err(|e| DataError::ImageUnreadable {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?
        .with_guessed_format()
        .map_err(|e| DataError::ImageUnreadable {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?
        .decode()
        .map_err(|e| DataError::ImageUnreadable {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    use image::DynamicImage as D;
    let data: Vec<f32> = match &img {
        D::ImageRgba8(_) | D::ImageRgb8(_) => img
            .to_rgba8()
            .into_raw()
            .into_iter()
            .map(|v| v as f32 / 255.0)
            .collect(),
        D::ImageRgba16(_) | D::ImageRgb16(_) => img
            .to_rgba16()
            .into_raw()
            .into_iter()
            .map(|v| v as f32 / 65535.0)
            .collect(),
        D::ImageRgba32F(_) | D::ImageRgb32F(_) => img.to_rgba32f().into_raw(),
        other => {
            return Err(DataError::UnsupportedChannels {
                path: path.to_path_buf(),
                layout: format!("{:?}", other.color()),
            });
        }
    };
    Ok(Rgba {
        width: img.width(),
        height: img.height(),
        data,
    })
}

/// Area (box) filter by an integer factor: each output pixel averages a factor x factor
/// block of RGBA; trailing rows/columns that do not fill a block are dropped.
pub(crate) fn downscale(img: &Rgba, factor: u32) -> Rgba {
    if factor == 1 {
        return Rgba {
            width: img.width,
            height: img.height,
            data: img.data.clone(),
        };
    }
    let (w, h) = (img.width / factor, img.height / factor);
    let mut out = vec![0.0f32; (w * h * 4) as usize];
    let norm = 1.0 / (factor * factor) as f32;
    for y in 0..h {
        for x in 0..w {
            let o = ((y * w + x) * 4) as usize;
            for dy in 0..factor {
                let row = ((y * factor + dy) * img.width + x * factor) as usize * 4;
                for dx in 0..factor as usize {
                    for c in 0..4 {
                        out[o + c] += img.data[row + dx * 4 + c];
                    }
                }
            }
            for c in 0..4 {
                out[o + c] *= norm;
            }
        }
    }
    Rgba {
        width: w,
        height: h,
        data: out,
    }
}

/// rgb * a + (1 - a): RGB on a white background.
pub(crate) fn composite_white(img: &Rgba) -> Vec<f32> {
    img.data
        .chunks_exact(4)
        .flat_map(|p| {
            let a = p[3];
            [p[0] * a + 1.0 - a, p[1] * a + 1.0 - a, p[2] * a + 1.0 - a]
        })
        .collect()
}
