//! sensor_msgs/CompressedImage payloads (image_transport's `compressed`
//! stream: JPEG or PNG), decoded with OpenCV. The header's size is read
//! first and checked against what the caller expects, so that a lying
//! file (a 60000 x 60000 JPEG of a few bytes) is refused before OpenCV
//! allocates for it; a payload that does not decode is a bad image.

use std::io::Cursor;

use opencv::core::Mat;
use opencv::imgcodecs;
use opencv::prelude::*;

use super::preprocess::{Encoding, PreprocessError, RawImage};

/// A decoded frame, BGR8 and tightly packed (OpenCV's order).
#[derive(Debug, Clone, PartialEq)]
pub struct DecodedImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

impl DecodedImage {
    pub fn raw(&self) -> RawImage<'_> {
        RawImage {
            width: self.width,
            height: self.height,
            step: self.width as usize * 3,
            encoding: Encoding::Bgr8,
            data: &self.data,
        }
    }
}

/// The image size a JPEG or PNG header claims, without decoding it.
pub fn compressed_size(bytes: &[u8]) -> Result<(u32, u32), PreprocessError> {
    image::io::Reader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| PreprocessError::Compressed(e.to_string()))?
        .into_dimensions()
        .map_err(|e| PreprocessError::Compressed(format!("not a JPEG or PNG image: {e}")))
}

/// A JPEG that stops before its end-of-image marker, or a PNG before its
/// IEND chunk, was cut in transit (a dropped packet of a WiFi stream):
/// libjpeg would fill the missing rows with grey and call it a frame.
fn check_complete(bytes: &[u8]) -> Result<(), PreprocessError> {
    const PNG_END: [u8; 8] = [0x49, 0x45, 0x4E, 0x44, 0xAE, 0x42, 0x60, 0x82];
    let complete = if bytes.starts_with(&[0xFF, 0xD8]) {
        bytes.ends_with(&[0xFF, 0xD9])
    } else if bytes.starts_with(&[0x89, b'P', b'N', b'G']) {
        bytes.ends_with(&PNG_END)
    } else {
        false
    };
    if complete {
        Ok(())
    } else {
        Err(PreprocessError::Compressed(format!(
            "{} bytes that are not a complete JPEG or PNG (cut short?)",
            bytes.len()
        )))
    }
}

/// Decodes `bytes` if it is a complete JPEG or PNG whose header says
/// `width` x `height`.
pub fn decode_compressed(bytes: &[u8], width: u32, height: u32) -> Result<DecodedImage, PreprocessError> {
    let (w, h) = compressed_size(bytes)?;
    check_complete(bytes)?;
    if (w, h) != (width, height) {
        return Err(PreprocessError::Compressed(format!(
            "{w}x{h} compressed image, but the camera is {width}x{height}"
        )));
    }
    let buf = Mat::from_slice(bytes)?;
    let decoded = imgcodecs::imdecode(&buf, imgcodecs::IMREAD_COLOR)?;
    if decoded.empty() || decoded.cols() as u32 != w || decoded.rows() as u32 != h || decoded.channels() != 3 {
        return Err(PreprocessError::Compressed(format!(
            "OpenCV could not decode the {w}x{h} image (truncated or corrupt)"
        )));
    }
    let data = if decoded.is_continuous() {
        decoded.data_bytes()?.to_vec()
    } else {
        decoded.try_clone()?.data_bytes()?.to_vec()
    };
    Ok(DecodedImage {
        width: w,
        height: h,
        data,
    })
}

/// Encodes a tightly packed RGB8 frame as JPEG (for tests, bags and the
/// plant's compressed stream).
pub fn encode_jpeg(rgb: &[u8], width: u32, height: u32, quality: i32) -> Result<Vec<u8>, PreprocessError> {
    let raw = RawImage::rgb8(width, height, rgb);
    raw.validate()?;
    let mut rgb_mat = Mat::default();
    super::preprocess::Preprocessor::to_rgb(&raw, &mut rgb_mat)?;
    let mut bgr = Mat::default();
    opencv::imgproc::cvt_color(&rgb_mat, &mut bgr, opencv::imgproc::COLOR_RGB2BGR, 0)?;
    let mut out = opencv::core::Vector::<u8>::new();
    let params = opencv::core::Vector::<i32>::from_slice(&[imgcodecs::IMWRITE_JPEG_QUALITY, quality.clamp(1, 100)]);
    imgcodecs::imencode(".jpg", &bgr, &mut out, &params)?;
    Ok(out.to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Red rises along x, green along y, blue is constant.
    fn picture(w: u32, h: u32) -> Vec<u8> {
        (0..w * h)
            .flat_map(|i| [((i % w) * 255 / w) as u8, ((i / w) * 255 / h) as u8, 200])
            .collect()
    }

    #[test]
    fn a_jpeg_round_trips_to_bgr_of_its_size() {
        let rgb = picture(64, 48);
        let jpeg = encode_jpeg(&rgb, 64, 48, 95).unwrap();
        let decoded = decode_compressed(&jpeg, 64, 48).unwrap();
        assert_eq!(
            (decoded.width, decoded.height, decoded.data.len()),
            (64, 48, 64 * 48 * 3)
        );
        decoded.raw().validate().unwrap();
        // BGR: the first byte of the decoded pixel is the source's blue.
        let i = (20 * 64 + 40) * 3;
        assert!(
            (decoded.data[i] as i32 - 200).abs() < 12,
            "{:?}",
            &decoded.data[i..i + 3]
        );
        assert!(
            (decoded.data[i + 2] as i32 - rgb[i] as i32).abs() < 12,
            "{:?}",
            &decoded.data[i..i + 3]
        );
        assert!(matches!(
            decode_compressed(&jpeg, 640, 480),
            Err(PreprocessError::Compressed(_))
        ));
    }

    #[test]
    fn truncated_and_garbage_payloads_are_bad_images() {
        let jpeg = encode_jpeg(&picture(64, 48), 64, 48, 90).unwrap();
        for bad in [
            &jpeg[..jpeg.len() / 3],
            &jpeg[..jpeg.len() - 2],
            &jpeg[..20],
            &[][..],
            b"not an image at all",
        ] {
            assert!(decode_compressed(bad, 64, 48).is_err(), "{} bytes", bad.len());
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]
        /// Arbitrary bytes, or a real JPEG with bytes flipped or cut,
        /// never panic and never give a frame of another size.
        #[test]
        fn arbitrary_bytes_never_panic(
            garbage in proptest::collection::vec(any::<u8>(), 0..2000),
            flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..8),
            cut in any::<usize>(),
            use_jpeg in any::<bool>(),
        ) {
            let mut bytes = if use_jpeg { encode_jpeg(&picture(64, 48), 64, 48, 80).unwrap() } else { garbage };
            let n = bytes.len().max(1);
            for (at, v) in flips {
                if let Some(b) = bytes.get_mut(at % n) {
                    *b = v;
                }
            }
            bytes.truncate(cut % (n + 1));
            if let Ok(d) = decode_compressed(&bytes, 64, 48) {
                prop_assert_eq!((d.width, d.height, d.data.len()), (64, 48, 64 * 48 * 3));
            }
        }
    }
}
