//! Camera messages to RGB8 frames of the dataset's size: raw `sensor_msgs/Image` in `rgb8`,
//! `bgr8` or `mono8`, and `CompressedImage` in JPEG or PNG. Sizes and allocations are bounded,
//! so a corrupt message is an error, never a panic or an out-of-memory.

use super::messages::{CompressedImage, Image};
use crate::codec::{self, MAX_SIDE, Rgb8Image};

/// Decodes a raw image.
pub fn decode_raw(message: &Image) -> Result<Rgb8Image, String> {
    let (w, h) = (message.width, message.height);
    if w == 0 || h == 0 || w > MAX_SIDE || h > MAX_SIDE {
        return Err(format!("image size {w}×{h} outside 1..={MAX_SIDE}"));
    }
    let channels = match message.encoding.as_str() {
        "rgb8" | "bgr8" => 3,
        "mono8" => 1,
        other => return Err(format!("image encoding {other:?} is not supported (rgb8, bgr8, mono8)")),
    };
    let row = w as usize * channels;
    let step = message.step as usize;
    if step < row {
        return Err(format!("step {step} is shorter than a row of {row} bytes"));
    }
    let needed = step * (h as usize - 1) + row;
    if message.data.len() < needed {
        return Err(format!(
            "{} bytes of pixels, {w}×{h} {} needs {needed}",
            message.data.len(),
            message.encoding
        ));
    }
    let mut rgb = Vec::with_capacity(w as usize * h as usize * 3);
    for y in 0..h as usize {
        let line = &message.data[y * step..y * step + row];
        match message.encoding.as_str() {
            "rgb8" => rgb.extend_from_slice(line),
            "bgr8" => line.chunks_exact(3).for_each(|p| rgb.extend_from_slice(&[p[2], p[1], p[0]])),
            _ => line.iter().for_each(|&v| rgb.extend_from_slice(&[v, v, v])),
        }
    }
    Rgb8Image::new(w, h, rgb).map_err(|e| e.to_string())
}

/// Decodes a compressed image; the format string names the codec (`jpeg`, `png`, or a ROS
/// `"bgr8; jpeg compressed bgr8"` form).
pub fn decode_compressed(message: &CompressedImage) -> Result<Rgb8Image, String> {
    let format = message.format.to_ascii_lowercase();
    let decoded = if format.contains("jpeg") || format.contains("jpg") {
        codec::decode_jpeg(&message.data)
    } else if format.contains("png") {
        codec::decode_png(&message.data)
    } else {
        return Err(format!("compressed image format {:?} is not supported (jpeg, png)", message.format));
    };
    decoded.map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn cases(default: u32) -> u32 {
        std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(default)
    }

    #[test]
    fn bgr_and_mono_become_rgb() {
        let bgr = Image {
            width: 2,
            height: 1,
            encoding: "bgr8".into(),
            step: 6,
            data: vec![1, 2, 3, 4, 5, 6],
            ..Image::default()
        };
        assert_eq!(decode_raw(&bgr).unwrap().rgb, vec![3, 2, 1, 6, 5, 4]);
        let mono = Image {
            width: 1,
            height: 2,
            encoding: "mono8".into(),
            step: 4,
            data: vec![9, 0, 0, 0, 7],
            ..Image::default()
        };
        assert_eq!(decode_raw(&mono).unwrap().rgb, vec![9, 9, 9, 7, 7, 7]);
    }

    #[test]
    fn unsupported_encodings_are_named() {
        let rgba = Image {
            width: 1,
            height: 1,
            encoding: "rgba16".into(),
            step: 8,
            data: vec![0; 8],
            ..Image::default()
        };
        assert!(decode_raw(&rgba).unwrap_err().contains("rgba16"));
        let tiff = CompressedImage { format: "tiff".into(), ..CompressedImage::default() };
        assert!(decode_compressed(&tiff).unwrap_err().contains("tiff"));
    }

    #[test]
    fn png_and_jpeg_decode_and_resize() {
        let source = Rgb8Image::from_fn(8, 6, |x, y| [x as u8 * 30, y as u8 * 40, 100]);
        for (format, data) in
            [("png", source.encode_png().unwrap()), ("jpeg", source.encode_jpeg(90).unwrap())]
        {
            let decoded = decode_compressed(&CompressedImage {
                format: format.into(),
                data,
                ..CompressedImage::default()
            })
            .unwrap();
            assert_eq!((decoded.width, decoded.height), (8, 6));
            let fitted = decoded.resized(4, 3);
            assert_eq!((fitted.width, fitted.height, fitted.rgb.len()), (4, 3, 36));
        }
    }

    proptest! {
        // PROPTEST_CASES raises the count for long runs (see the README's fuzzing note).
        #![proptest_config(ProptestConfig { cases: cases(2048), ..ProptestConfig::default() })]

        #[test]
        fn image_decoders_never_panic(
            data in proptest::collection::vec(any::<u8>(), 0..2048),
            width in 0u32..64, height in 0u32..64, step in 0u32..256, encoding in 0usize..4, png in any::<bool>(),
        ) {
            let encoding = ["rgb8", "bgr8", "mono8", "yuv422"][encoding].to_string();
            let _ = decode_raw(&Image { width, height, step, encoding, data: data.clone(), ..Image::default() });
            let format = if png { "png" } else { "jpeg" }.to_string();
            let _ = decode_compressed(&CompressedImage { format, data, ..CompressedImage::default() });
        }

        #[test]
        fn decoders_never_panic_on_damaged_png_and_jpeg(
            cut in 8usize..1200,
            flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..6),
            jpeg in any::<bool>(),
        ) {
            let source = Rgb8Image::from_fn(12, 9, |x, y| [x as u8 * 20, y as u8 * 25, 7]);
            let (mut data, format) =
                if jpeg { (source.encode_jpeg(75).unwrap(), "jpeg") } else { (source.encode_png().unwrap(), "png") };
            for (at, value) in flips {
                let n = data.len();
                data[at % n] = value;
            }
            data.truncate(cut.min(data.len()));
            let _ = decode_compressed(&CompressedImage { format: format.into(), data, ..CompressedImage::default() });
        }
    }
}
