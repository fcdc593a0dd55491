//! RGB8 rasters and the codecs the datasets and recordings use: PNG (LeRobot's `image`
//! features, MCAP `CompressedImage`), JPEG (MCAP `CompressedImage`) and the resampling that
//! fits a frame to the dataset's size. Sizes and allocations are bounded, so a corrupt or
//! hostile file is an error, never a panic or an out-of-memory.

use std::io::Cursor;
use zune_core::bytestream::ZCursor;
use zune_core::colorspace::ColorSpace;
use zune_core::options::DecoderOptions;

/// Largest side accepted, in pixels.
pub const MAX_SIDE: u32 = 8192;

/// Most bytes one decode may allocate.
const MAX_DECODE_BYTES: usize = 512 * 1024 * 1024;

/// Why an image could not be decoded or encoded.
#[derive(Debug, thiserror::Error)]
pub enum CodecError {
    /// PNG bytes the decoder refused.
    #[error("PNG: {0}")]
    PngDecode(#[from] png::DecodingError),
    /// A PNG the encoder could not write.
    #[error("PNG: {0}")]
    PngEncode(#[from] png::EncodingError),
    /// JPEG bytes the decoder refused.
    #[error("JPEG: {0}")]
    JpegDecode(#[from] zune_jpeg::errors::DecodeErrors),
    /// A JPEG the encoder could not write.
    #[error("JPEG: {0}")]
    JpegEncode(#[from] jpeg_encoder::EncodingError),
    /// An image outside what is accepted: its sides, its pixel count or its layout.
    #[error("{width}×{height} image: {reason}")]
    Invalid {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
        /// What is wrong with it.
        reason: String,
    },
}

/// An RGB8 raster: `[height, width, 3]`, row-major.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Rgb8Image {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width × height × 3` bytes.
    pub rgb: Vec<u8>,
}

impl Rgb8Image {
    /// Wraps pixels, checking that they fill `width × height` and that both sides are in
    /// `1..=MAX_SIDE`.
    pub fn new(width: u32, height: u32, rgb: Vec<u8>) -> Result<Self, CodecError> {
        check_pixels(width, height, rgb.len())?;
        Ok(Self { width, height, rgb })
    }

    /// An image whose pixel `(x, y)` is `pixel(x, y)`.
    pub fn from_fn(width: u32, height: u32, mut pixel: impl FnMut(u32, u32) -> [u8; 3]) -> Self {
        let mut rgb = Vec::with_capacity(width as usize * height as usize * 3);
        for y in 0..height {
            for x in 0..width {
                rgb.extend_from_slice(&pixel(x, y));
            }
        }
        Self { width, height, rgb }
    }

    /// The image (both sides ≥ 1) resampled to `width × height` with a triangle (bilinear) filter whose
    /// support widens with the reduction, so a downscale averages every source pixel it
    /// covers instead of skipping some; an image already of that size is returned as is.
    pub fn resized(self, width: u32, height: u32) -> Self {
        if self.width == width && self.height == height {
            return self;
        }
        // Horizontal pass into f32 rows, then the vertical pass; rounding happens once.
        let horizontal = resample_axis(self.width as usize, width as usize);
        let vertical = resample_axis(self.height as usize, height as usize);
        let (source_width, out_width) = (self.width as usize, width as usize);
        let mut rows = vec![0f32; self.height as usize * out_width * 3];
        for y in 0..self.height as usize {
            let source = &self.rgb[y * source_width * 3..(y + 1) * source_width * 3];
            let row = &mut rows[y * out_width * 3..(y + 1) * out_width * 3];
            for (x, taps) in horizontal.iter().enumerate() {
                for &(at, weight) in taps {
                    for c in 0..3 {
                        row[x * 3 + c] += weight * f32::from(source[at * 3 + c]);
                    }
                }
            }
        }
        let mut rgb = vec![0u8; height as usize * out_width * 3];
        for (y, taps) in vertical.iter().enumerate() {
            let out = &mut rgb[y * out_width * 3..(y + 1) * out_width * 3];
            for (i, value) in out.iter_mut().enumerate() {
                let sum: f32 = taps.iter().map(|&(at, weight)| weight * rows[at * out_width * 3 + i]).sum();
                *value = sum.round().clamp(0.0, 255.0) as u8;
            }
        }
        Self { width, height, rgb }
    }

    /// PNG bytes of the image ([`encode_png`]).
    pub fn encode_png(&self) -> Result<Vec<u8>, CodecError> {
        encode_png(self.width, self.height, &self.rgb)
    }

    /// Baseline JPEG bytes of the image at `quality` (1–100).
    pub fn encode_jpeg(&self, quality: u8) -> Result<Vec<u8>, CodecError> {
        let side = |v: u32| {
            u16::try_from(v).map_err(|_| CodecError::Invalid {
                width: self.width,
                height: self.height,
                reason: "JPEG sides are at most 65535".into(),
            })
        };
        let (width, height) = (side(self.width)?, side(self.height)?);
        let mut out = Vec::new();
        jpeg_encoder::Encoder::new(&mut out, quality).encode(
            &self.rgb,
            width,
            height,
            jpeg_encoder::ColorType::Rgb,
        )?;
        Ok(out)
    }
}

/// PNG bytes of RGB8 pixels (`[height, width, 3]`), compressed fast with the `Sub` filter:
/// camera frames are written once per step of a collection, so encoding speed beats size.
pub fn encode_png(width: u32, height: u32, rgb: &[u8]) -> Result<Vec<u8>, CodecError> {
    check_pixels(width, height, rgb.len())?;
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_compression(png::Compression::Fast);
    encoder.set_filter(png::Filter::Sub);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(rgb)?;
    writer.finish()?;
    Ok(out)
}

/// Decodes PNG bytes of any colour type and depth into RGB8: palettes expanded, 16-bit
/// samples cut to their high byte, grey repeated over the channels, alpha dropped.
pub fn decode_png(bytes: &[u8]) -> Result<Rgb8Image, CodecError> {
    let mut decoder =
        png::Decoder::new_with_limits(Cursor::new(bytes), png::Limits { bytes: MAX_DECODE_BYTES });
    decoder.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = decoder.read_info()?;
    let (width, height) = (reader.info().width, reader.info().height);
    check_size(width, height)?;
    let size = reader.output_buffer_size().ok_or_else(|| CodecError::Invalid {
        width,
        height,
        reason: "its decoded size overflows".into(),
    })?;
    let mut buffer = vec![0; size];
    let frame = reader.next_frame(&mut buffer)?;
    let channels = match frame.color_type {
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        png::ColorType::Indexed => {
            return Err(CodecError::Invalid { width, height, reason: "palette left unexpanded".into() });
        }
    };
    let (width, height) = (frame.width, frame.height);
    let row = width as usize * channels;
    let mut rgb = Vec::with_capacity(width as usize * height as usize * 3);
    for line in buffer.chunks(frame.line_size).take(height as usize) {
        for pixel in line[..row].chunks_exact(channels) {
            match channels {
                1 | 2 => rgb.extend_from_slice(&[pixel[0]; 3]),
                _ => rgb.extend_from_slice(&pixel[..3]),
            }
        }
    }
    Rgb8Image::new(width, height, rgb)
}

/// Decodes JPEG bytes (baseline or progressive, grey, YCbCr or CMYK) into RGB8; a damaged
/// stream decodes as far as it goes where the decoder can tell, as camera drivers' JPEGs
/// sometimes need.
pub fn decode_jpeg(bytes: &[u8]) -> Result<Rgb8Image, CodecError> {
    let options = DecoderOptions::default()
        .jpeg_set_out_colorspace(ColorSpace::RGB)
        .set_strict_mode(false)
        .set_max_width(MAX_SIDE as usize)
        .set_max_height(MAX_SIDE as usize);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), options);
    let rgb = decoder.decode()?;
    let (width, height) = decoder.dimensions().map(|(w, h)| (w as u32, h as u32)).unwrap_or((0, 0));
    Rgb8Image::new(width, height, rgb)
}

/// Checks the sides ([`check_size`]) and that `bytes` of RGB8 fill them.
fn check_pixels(width: u32, height: u32, bytes: usize) -> Result<(), CodecError> {
    check_size(width, height)?;
    let needed = width as usize * height as usize * 3;
    if bytes != needed {
        return Err(CodecError::Invalid {
            width,
            height,
            reason: format!("{bytes} bytes of pixels, RGB8 needs {needed}"),
        });
    }
    Ok(())
}

fn check_size(width: u32, height: u32) -> Result<(), CodecError> {
    if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
        return Err(CodecError::Invalid {
            width,
            height,
            reason: format!("sides must be in 1..={MAX_SIDE}"),
        });
    }
    Ok(())
}

/// For each output index along an axis of `from` samples resampled to `to`, the source
/// indices it reads and their weights (summing to 1).
fn resample_axis(from: usize, to: usize) -> Vec<Vec<(usize, f32)>> {
    let scale = from as f32 / to as f32;
    // Downscaling widens the triangle to the reduction; upscaling keeps it one sample wide.
    let spread = scale.max(1.0);
    (0..to)
        .map(|out| {
            let centre = (out as f32 + 0.5) * scale - 0.5;
            let first = (centre - spread).floor().max(0.0) as usize;
            let last = ((centre + spread).ceil() as usize).min(from - 1);
            // The nearest sample is at most half a sample from the centre, so never all zero.
            let mut taps: Vec<(usize, f32)> = (first..=last)
                .map(|at| (at, (1.0 - ((at as f32 - centre) / spread).abs()).max(0.0)))
                .filter(|&(_, weight)| weight > 0.0)
                .collect();
            let total: f32 = taps.iter().map(|&(_, weight)| weight).sum();
            taps.iter_mut().for_each(|(_, weight)| *weight /= total);
            taps
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(width: u32, height: u32) -> Rgb8Image {
        Rgb8Image::from_fn(width, height, |x, y| [(x * 30) as u8, (y * 40) as u8, 100])
    }

    #[test]
    fn png_round_trips_exactly() {
        let image = gradient(7, 5);
        assert_eq!(decode_png(&image.encode_png().unwrap()).unwrap(), image);
    }

    #[test]
    fn grey_and_alpha_pngs_become_rgb() {
        let mut grey_alpha = Vec::new();
        {
            let mut encoder = png::Encoder::new(&mut grey_alpha, 2, 1);
            encoder.set_color(png::ColorType::GrayscaleAlpha);
            encoder.set_depth(png::BitDepth::Eight);
            let mut writer = encoder.write_header().unwrap();
            writer.write_image_data(&[9, 255, 200, 0]).unwrap();
        }
        assert_eq!(decode_png(&grey_alpha).unwrap().rgb, [9, 9, 9, 200, 200, 200]);
        let mut deep = Vec::new();
        {
            let mut encoder = png::Encoder::new(&mut deep, 1, 1);
            encoder.set_color(png::ColorType::Rgba);
            encoder.set_depth(png::BitDepth::Sixteen);
            let mut writer = encoder.write_header().unwrap();
            writer.write_image_data(&[0x12, 0x34, 0xab, 0xcd, 0xff, 0x00, 0x00, 0x00]).unwrap();
        }
        assert_eq!(decode_png(&deep).unwrap().rgb, [0x12, 0xab, 0xff]);
    }

    #[test]
    fn jpeg_round_trips_within_its_loss() {
        let image = gradient(8, 6);
        let decoded = decode_jpeg(&image.encode_jpeg(95).unwrap()).unwrap();
        assert_eq!((decoded.width, decoded.height), (8, 6));
        let worst = image.rgb.iter().zip(&decoded.rgb).map(|(a, b)| a.abs_diff(*b)).max().unwrap();
        assert!(worst <= 12, "a quality-95 JPEG is off by {worst}");
    }

    #[test]
    fn a_uniform_image_stays_uniform_at_any_size() {
        let flat = Rgb8Image::from_fn(13, 7, |_, _| [17, 200, 3]);
        for (w, h) in [(4, 3), (26, 14), (1, 1), (13, 2)] {
            let resized = flat.clone().resized(w, h);
            assert_eq!((resized.width, resized.height), (w, h));
            assert!(resized.rgb.chunks(3).all(|p| p == [17, 200, 3]), "{w}×{h}");
        }
    }

    #[test]
    fn halving_averages_each_pair_and_doubling_interpolates() {
        // One row 0, 100, 200, 250: a 2:1 reduction's triangle spans the pair and half of each
        // neighbour, weights ¼ ¾ ¾ ¼ around the pair's centre, the edge renormalised.
        let row = Rgb8Image::new(4, 1, [0, 100, 200, 250].iter().flat_map(|&v| [v; 3]).collect()).unwrap();
        let halved = row.clone().resized(2, 1);
        let red: Vec<u8> = halved.rgb.chunks(3).map(|p| p[0]).collect();
        // (0·¾ + 100·¾ + 200·¼) / 1.75 and (100·¼ + 200·¾ + 250·¾) / 1.75.
        assert_eq!(red, [71, 207]);
        let doubled =
            Rgb8Image::new(2, 1, [0, 100].iter().flat_map(|&v| [v; 3]).collect()).unwrap().resized(4, 1);
        let red: Vec<u8> = doubled.rgb.chunks(3).map(|p| p[0]).collect();
        assert_eq!(red, [0, 25, 75, 100]);
    }

    #[test]
    fn sizes_outside_the_bounds_are_refused() {
        assert!(matches!(Rgb8Image::new(0, 4, vec![]), Err(CodecError::Invalid { .. })));
        assert!(matches!(Rgb8Image::new(2, 2, vec![0; 11]), Err(CodecError::Invalid { .. })));
        // A valid 1-bit PNG one pixel wider than accepted: refused before its pixels expand.
        let mut wide = Vec::new();
        {
            let mut encoder = png::Encoder::new(&mut wide, MAX_SIDE + 1, 1);
            encoder.set_color(png::ColorType::Grayscale);
            encoder.set_depth(png::BitDepth::One);
            let mut writer = encoder.write_header().unwrap();
            writer.write_image_data(&vec![0; (MAX_SIDE as usize + 1).div_ceil(8)]).unwrap();
        }
        let error = decode_png(&wide).unwrap_err().to_string();
        assert!(error.contains("8193×1"), "{error}");
    }
}
