//! The one transform between observations and the model's tensors, shared by the
//! training batcher and every runtime path (the closed loop, the policy server): camera
//! images to pixels in `[-1, 1]`, and rows of numbers to matrices. States and chunks are
//! normalised before they get here, by the run's `norm_stats.json`
//! ([`sparkvla_data::stats::NormStats`]) in both.

use burn::tensor::{Device, Tensor, TensorData};
use sparkvla_data::loader::CameraImage;

use crate::error::ModelError;

/// Camera images as the vision tower takes them: RGB8 scaled to `[-1, 1]`.
///
/// # Shapes
/// - `rows`: `b` rows of `c` images, each `[size, size, 3]` → `[b, c, 3, size, size]`
pub fn pixels(
    rows: &[&[CameraImage]],
    cameras: usize,
    size: usize,
    device: &Device,
) -> Result<Tensor<5>, ModelError> {
    let b = rows.len();
    let mut values = Vec::with_capacity(b * cameras * 3 * size * size);
    for images in rows {
        if images.len() != cameras {
            return Err(ModelError::Input {
                field: "model.cameras".into(),
                message: format!("is {cameras}, an observation has {} images", images.len()),
            });
        }
        for image in *images {
            let (width, height) = (image.width as usize, image.height as usize);
            if width != size || height != size || image.rgb.len() != width * height * 3 {
                return Err(ModelError::Input {
                    field: "model.vision.image_size".into(),
                    message: format!(
                        "is {size}, camera `{}` is {}×{} with {} bytes",
                        image.camera,
                        image.width,
                        image.height,
                        image.rgb.len()
                    ),
                });
            }
            for channel in 0..3 {
                values.extend(image.rgb.iter().skip(channel).step_by(3).map(|&v| f32::from(v) / 127.5 - 1.0));
            }
        }
    }
    Ok(Tensor::from_data(TensorData::new(values, [b, cameras, 3, size, size]), device))
}

/// Rows of equal width as one float tensor `[rows.len(), width]`.
pub fn matrix(rows: &[&[f32]], width: usize, device: &Device) -> Tensor<2> {
    let values: Vec<f32> = rows.iter().flat_map(|row| row.iter().copied()).collect();
    Tensor::from_data(TensorData::new(values, [rows.len(), width]), device)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(camera: &str, size: u32, fill: u8) -> CameraImage {
        CameraImage {
            camera: camera.into(),
            height: size,
            width: size,
            rgb: vec![fill; (size * size * 3) as usize],
        }
    }

    #[test]
    fn pixels_span_minus_one_to_one_and_refuse_what_does_not_fit() {
        let device = Device::flex();
        let row = [image("a", 2, 0), image("b", 2, 255)];
        let values =
            pixels(&[&row], 2, 2, &device).unwrap().into_data().convert::<f32>().try_to_vec::<f32>().unwrap();
        assert_eq!(values.len(), 24);
        assert!(values[..12].iter().all(|&v| v == -1.0) && values[12..].iter().all(|&v| v == 1.0));
        let error = pixels(&[&row[..1]], 2, 2, &device).unwrap_err().to_string();
        assert!(error.contains("model.cameras"), "{error}");
        let error = pixels(&[&row], 2, 4, &device).unwrap_err().to_string();
        assert!(error.contains("model.vision.image_size") && error.contains("camera `a` is 2×2"), "{error}");
        let mut short = image("a", 2, 0);
        short.rgb.pop();
        let error = pixels(&[&[short, image("b", 2, 0)]], 2, 2, &device).unwrap_err().to_string();
        assert!(error.contains("11 bytes"), "{error}");
    }
}
