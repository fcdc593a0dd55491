//! Decoded camera images, whatever the feature's storage: PNG in the parquet (LeRobot's
//! `image` features, decoded by [`crate::codec`]) or frames of an mp4 (`video` features,
//! [`crate::video`]).

use crate::codec::{self, CodecError, Rgb8Image};

/// How a camera feature is stored.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum CameraStorage {
    /// PNG bytes in a `{bytes, path}` struct column of the data parquet.
    Image,
    /// Frames of mp4 files under `videos/`, as `info.json` describes them.
    Video {
        /// Codec from `info.json` (`av1`, `h264`, `hevc`, …); empty when it does not say.
        codec: String,
        /// Pixel format from `info.json` (`yuv420p`, …); empty when it does not say.
        pixel_format: String,
    },
}

/// A decoded camera image.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CameraImage {
    /// Feature key.
    pub camera: String,
    /// Height in pixels.
    pub height: u32,
    /// Width in pixels.
    pub width: u32,
    /// `[height, width, 3]` RGB8, row-major.
    pub rgb: Vec<u8>,
}

impl CameraImage {
    /// The image resized to `side × side` as imported camera frames are
    /// ([`Rgb8Image::resized`]); one of that size is returned as it is.
    pub fn fit_square(self, side: u32) -> Self {
        if self.width == side && self.height == side {
            return self;
        }
        let fitted = Rgb8Image { width: self.width, height: self.height, rgb: self.rgb }.resized(side, side);
        Self { camera: self.camera, height: side, width: side, rgb: fitted.rgb }
    }

    /// The image translated by `(dx, dy)` pixels (positive: content moves right and down),
    /// the uncovered border repeating the nearest edge pixel: a camera mounted slightly
    /// off, for training augmentation.
    pub fn shifted(&self, dx: i32, dy: i32) -> Self {
        if dx == 0 && dy == 0 {
            return self.clone();
        }
        let (w, h) = (self.width as i64, self.height as i64);
        let mut rgb = Vec::with_capacity(self.rgb.len());
        for y in 0..h {
            let source_y = (y - i64::from(dy)).clamp(0, h - 1);
            for x in 0..w {
                let source_x = (x - i64::from(dx)).clamp(0, w - 1);
                let at = ((source_y * w + source_x) * 3) as usize;
                rgb.extend_from_slice(&self.rgb[at..at + 3]);
            }
        }
        Self { camera: self.camera.clone(), height: self.height, width: self.width, rgb }
    }
}

/// Decodes PNG bytes into RGB8 ([`codec::decode_png`]).
pub fn decode_png(camera: &str, bytes: &[u8]) -> Result<CameraImage, CodecError> {
    let image = codec::decode_png(bytes)?;
    Ok(CameraImage { camera: camera.to_string(), height: image.height, width: image.width, rgb: image.rgb })
}

/// Encodes RGB8 (`[height, width, 3]`) as PNG ([`Rgb8Image::encode_png`]).
pub fn encode_png(width: u32, height: u32, rgb: &[u8]) -> Result<Vec<u8>, CodecError> {
    codec::encode_png(width, height, rgb)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 3×2 image whose red channel numbers its pixels row-major.
    fn numbered() -> CameraImage {
        let rgb = (0..6u8).flat_map(|i| [i, 0, 255]).collect();
        CameraImage { camera: "c".into(), height: 2, width: 3, rgb }
    }

    fn red(image: &CameraImage) -> Vec<u8> {
        image.rgb.chunks(3).map(|p| p[0]).collect()
    }

    #[test]
    fn a_shift_moves_the_content_and_repeats_the_edge_it_uncovers() {
        let image = numbered();
        assert_eq!(red(&image.shifted(0, 0)), [0, 1, 2, 3, 4, 5]);
        assert_eq!(red(&image.shifted(1, 0)), [0, 0, 1, 3, 3, 4]);
        assert_eq!(red(&image.shifted(-1, 0)), [1, 2, 2, 4, 5, 5]);
        assert_eq!(red(&image.shifted(0, 1)), [0, 1, 2, 0, 1, 2]);
        assert_eq!(red(&image.shifted(-2, -1)), [5, 5, 5, 5, 5, 5]);
        let moved = image.shifted(1, 1);
        assert_eq!((moved.width, moved.height, moved.camera.as_str()), (3, 2, "c"));
        assert!(moved.rgb.chunks(3).all(|p| p[1] == 0 && p[2] == 255));
    }
}
