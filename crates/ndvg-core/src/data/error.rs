//! What can be wrong with a scene folder: every variant names the file and what is wrong
//! with it (and the field or frame, where there is one).

use std::path::PathBuf;

use thiserror::Error;

#[derive(Debug, Error)]
pub enum DataError {
    #[error("scene folder {0} does not exist or is not a folder")]
    MissingFolder(PathBuf),
    #[error("{path}: missing (every D-NeRF scene has transforms_train/val/test.json)")]
    MissingJson { path: PathBuf },
    #[error("{path}: cannot be read: {message}")]
    UnreadableJson { path: PathBuf, message: String },
    #[error("{path}: malformed: {message}")]
    MalformedJson { path: PathBuf, message: String },
    #[error("{path}: the split has no frames")]
    EmptySplit { path: PathBuf },
    #[error("{json}: frame {frame}: image {image} does not exist")]
    MissingImage {
        json: PathBuf,
        frame: usize,
        image: PathBuf,
    },
    #[error("{path}: cannot decode image: {message}")]
    ImageUnreadable { path: PathBuf, message: String },
    #[error("{path}: unsupported channel layout {layout} (need RGB or RGBA)")]
    UnsupportedChannels { path: PathBuf, layout: String },
    #[error("{path}: image is {got_w}x{got_h} but {first} is {want_w}x{want_h}; all images of a scene must have one size")]
    SizeMismatch {
        path: PathBuf,
        got_w: u32,
        got_h: u32,
        first: PathBuf,
        want_w: u32,
        want_h: u32,
    },
    #[error("{json}: frame {frame}: transform_matrix {message}")]
    BadCamera {
        json: PathBuf,
        frame: usize,
        message: String,
    },
    #[error("{json}: frame {frame}: time {time} is outside [0, 1]")]
    TimeOutOfRange {
        json: PathBuf,
        frame: usize,
        time: f64,
    },
    #[error("{json}: camera_angle_x {value} is not a field of view in (0, pi)")]
    BadFieldOfView { json: PathBuf, value: f64 },
    #[error("{path}: {field}: {message}")]
    BadValue {
        path: PathBuf,
        field: String,
        message: String,
    },
    #[error("{json}: image {id} is listed but {image} does not exist")]
    MissingCaptureImage {
        json: PathBuf,
        id: String,
        image: PathBuf,
    },
    #[error("{}: no scene layout found: a D-NeRF scene has transforms_train.json, a nerfstudio folder transforms.json, a Nerfies/HyperNeRF capture dataset.json, metadata.json and scene.json", .0.display())]
    UnknownLayout(PathBuf),
    #[error("{path}: {format}: {message}")]
    UnsupportedFormat {
        path: PathBuf,
        format: &'static str,
        message: String,
    },
    #[error("downscale factor {factor} is invalid for {width}x{height} images (need 1 <= factor <= the image size)")]
    BadDownscale {
        factor: u32,
        width: u32,
        height: u32,
    },
}

/// [`DataError::BadValue`]: `field` of `path` holds something unusable.
pub(crate) fn bad_value(
    path: &std::path::Path,
    field: &str,
    message: impl Into<String>,
) -> DataError {
    DataError::BadValue {
        path: path.to_path_buf(),
        field: field.to_string(),
        message: message.into(),
    }
}
