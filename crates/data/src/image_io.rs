//! Decoding photos the way a place-recognition user needs: any of JPEG/PNG/WebP, EXIF orientation
//! applied (phone photos are often stored sideways), RGB, and hard limits so a hostile or broken file
//! (a decompression bomb, a truncated JPEG, a text file named .jpg) is an error naming the file, not a
//! crash or a 20 GB allocation.

use image::{ImageDecoder, ImageReader, Limits, RgbImage};
use std::fmt;
use std::path::{Path, PathBuf};

/// Limits applied before any pixel is decoded.
#[derive(Clone, Copy, Debug)]
pub struct ImageLimits {
    /// Largest accepted width or height, in pixels.
    pub max_side: u32,
    /// Largest accepted number of pixels (width x height).
    pub max_pixels: u64,
}

impl Default for ImageLimits {
    fn default() -> Self {
        // 100 MP covers every phone and DSLR photo; 16384 px is the longest side of common panoramas.
        ImageLimits { max_side: 16384, max_pixels: 100_000_000 }
    }
}

/// Why an image could not be read. The `Display` form names the file and the problem.
#[derive(Debug)]
pub struct ImageError {
    pub path: PathBuf,
    pub problem: String,
}

impl fmt::Display for ImageError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.path.display(), self.problem)
    }
}

impl std::error::Error for ImageError {}

fn err(path: &Path, problem: impl Into<String>) -> ImageError {
    ImageError { path: path.to_path_buf(), problem: problem.into() }
}

/// Decode `path` to 8-bit RGB with EXIF orientation applied.
pub fn load_rgb(path: &Path, limits: ImageLimits) -> Result<RgbImage, ImageError> {
    let meta = std::fs::metadata(path).map_err(|e| err(path, format!("cannot open: {e}")))?;
    if meta.is_dir() {
        return Err(err(path, "is a directory, not an image file"));
    }
    if meta.len() == 0 {
        return Err(err(path, "empty file (0 bytes)"));
    }
    let bytes = std::fs::read(path).map_err(|e| err(path, format!("cannot read: {e}")))?;
    decode_rgb(&bytes, limits).map_err(|p| err(path, p))
}

/// Decode image bytes (from a file or an upload) to RGB; the error is the problem, without a name.
pub fn decode_rgb(bytes: &[u8], limits: ImageLimits) -> Result<RgbImage, String> {
    if bytes.is_empty() {
        return Err("empty file (0 bytes)".into());
    }
    let reader = ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| format!("cannot read: {e}"))?;
    let Some(format) = reader.format() else {
        return Err("not a recognised image (expected JPEG, PNG or WebP)".into());
    };
    if format == image::ImageFormat::Jpeg && !jpeg_is_complete(bytes) {
        // The JPEG decoder fills a cut-off scan with grey and reports success; refuse instead.
        return Err("truncated JPEG (the image data ends before the end-of-image marker)".into());
    }
    let mut decoder = reader.into_decoder().map_err(|e| format!("corrupt {format:?} header: {e}"))?;
    let (w, h) = decoder.dimensions();
    if w == 0 || h == 0 {
        return Err(format!("image has zero size ({w}x{h})"));
    }
    if w > limits.max_side || h > limits.max_side || (w as u64) * (h as u64) > limits.max_pixels {
        return Err(format!(
            "image is {w}x{h}, over the limit of {} px a side / {} megapixels (refused before decoding)",
            limits.max_side,
            limits.max_pixels / 1_000_000
        ));
    }
    let mut dl = Limits::default();
    dl.max_image_width = Some(limits.max_side);
    dl.max_image_height = Some(limits.max_side);
    dl.max_alloc = Some(limits.max_pixels.saturating_mul(8));
    decoder.set_limits(dl).map_err(|e| format!("refused by decode limits: {e}"))?;
    let orientation = decoder.orientation().unwrap_or(image::metadata::Orientation::NoTransforms);
    let mut img = image::DynamicImage::from_decoder(decoder)
        .map_err(|e| format!("corrupt or truncated {format:?} data: {e}"))?;
    img.apply_orientation(orientation);
    Ok(img.into_rgb8())
}

/// True when an end-of-image marker (FF D9) follows the last start-of-scan marker (FF DA). Embedded
/// EXIF thumbnails end before the main scan, so their markers do not count.
fn jpeg_is_complete(bytes: &[u8]) -> bool {
    let last_sos = bytes.windows(2).rposition(|w| w == [0xff, 0xda]);
    match last_sos {
        Some(i) => bytes[i..].windows(2).any(|w| w == [0xff, 0xd9]),
        None => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str, bytes: &[u8]) -> (tempfile::TempDir, PathBuf) {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join(name);
        std::fs::write(&p, bytes).unwrap();
        (d, p)
    }

    fn shared(rel: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data").join(rel)
    }

    #[test]
    fn decodes_real_png_and_jpeg() {
        let png = load_rgb(&shared("tokyo-pair/database/tokyo_db.png"), ImageLimits::default()).unwrap();
        assert_eq!((png.width(), png.height()), (640, 480));
        let jpg = load_rgb(&shared("tokyo-pair/query/tokyo_query.jpg"), ImageLimits::default()).unwrap();
        assert!(jpg.width() >= 100 && jpg.height() >= 100);
    }

    /// Every extension the dataset importers list as an image (jpg, jpeg, png, webp, bmp,
    /// tif, tiff) decodes: a real photo re-encoded losslessly comes back pixel for pixel.
    #[test]
    fn decodes_every_listed_image_format() {
        let png = load_rgb(&shared("tokyo-pair/database/tokyo_db.png"), ImageLimits::default()).unwrap();
        for (ext, format) in [("bmp", image::ImageFormat::Bmp), ("tif", image::ImageFormat::Tiff), ("tiff", image::ImageFormat::Tiff), ("webp", image::ImageFormat::WebP)] {
            let mut bytes = std::io::Cursor::new(Vec::new());
            png.write_to(&mut bytes, format).unwrap();
            let (_d, p) = tmp(&format!("photo.{ext}"), bytes.get_ref());
            let back = load_rgb(&p, ImageLimits::default()).unwrap_or_else(|e| panic!("{ext}: {e}"));
            assert_eq!((back.width(), back.height()), (640, 480), "{ext}");
            assert!(back.as_raw() == png.as_raw(), "{ext}: pixels differ after a lossless round trip");
        }
    }

    #[test]
    fn bad_inputs_are_named_errors() {
        let real = std::fs::read(shared("imagenet-sanity/dog.jpg")).unwrap();
        let (_d1, truncated) = tmp("truncated.jpg", &real[..real.len() / 3]);
        let (_d2, zero) = tmp("zero.jpg", b"");
        let (_d3, text) = tmp("notes.jpg", b"this is a text file, not a photo\n");
        // A valid PNG signature + IHDR chunk declaring 30000 x 30000 pixels, and nothing else.
        let mut bomb = vec![0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a, 0, 0, 0, 13];
        let mut ihdr = b"IHDR".to_vec();
        ihdr.extend_from_slice(&30000u32.to_be_bytes());
        ihdr.extend_from_slice(&30000u32.to_be_bytes());
        ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
        let crc = crc32(&ihdr);
        bomb.extend_from_slice(&ihdr);
        bomb.extend_from_slice(&crc.to_be_bytes());
        // A tiny IDAT (zlib stream of ten zero bytes) and IEND, so the header parses like a real file.
        for (kind, body) in [(&b"IDAT"[..], &[0x78, 0x9c, 0x63, 0x60, 0x80, 0, 0, 0, 0x0a, 0, 1][..]), (&b"IEND"[..], &[][..])] {
            bomb.extend_from_slice(&(body.len() as u32).to_be_bytes());
            let mut chunk = kind.to_vec();
            chunk.extend_from_slice(body);
            bomb.extend_from_slice(&chunk);
            bomb.extend_from_slice(&crc32(&chunk).to_be_bytes());
        }
        let (_d4, big) = tmp("bomb.png", &bomb);
        let dir = tempfile::tempdir().unwrap();

        let cases: Vec<(&Path, &str)> = vec![
            (&truncated, "truncated"),
            (&zero, "empty file"),
            (&text, "not a recognised image"),
            (&big, "30000x30000"),
            (dir.path(), "is a directory"),
        ];
        for (p, want) in cases {
            let msg = match load_rgb(p, ImageLimits::default()) {
                Ok(_) => panic!("{} must fail", p.display()),
                Err(e) => e.to_string(),
            };
            assert!(msg.contains(&p.display().to_string()), "{msg} must name the file");
            assert!(msg.contains(want), "{msg} must say {want}");
        }
        let missing = load_rgb(Path::new("/nonexistent/x.jpg"), ImageLimits::default()).unwrap_err();
        assert!(missing.to_string().contains("cannot open"));
    }

    #[test]
    fn exif_orientation_is_applied() {
        // Encode a 4x2 JPEG, then splice in an EXIF APP1 segment saying "rotate 90 CW" (orientation 6).
        let mut img = RgbImage::new(4, 2);
        img.put_pixel(0, 0, image::Rgb([255, 0, 0]));
        let mut jpg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpg, 100).encode_image(&img).unwrap();
        let tiff: [u8; 26] = [
            b'M', b'M', 0, 42, 0, 0, 0, 8, // big-endian TIFF header, IFD at 8
            0, 1, // one entry
            0x01, 0x12, 0, 3, 0, 0, 0, 1, 0, 6, 0, 0, // Orientation (SHORT) = 6
            0, 0, 0, 0, // no next IFD
        ];
        let mut app1 = b"Exif\0\0".to_vec();
        app1.extend_from_slice(&tiff);
        let len = (app1.len() + 2) as u16;
        let mut out = jpg[..2].to_vec(); // SOI
        out.extend_from_slice(&[0xff, 0xe1]);
        out.extend_from_slice(&len.to_be_bytes());
        out.extend_from_slice(&app1);
        out.extend_from_slice(&jpg[2..]);
        let rgb = decode_rgb(&out, ImageLimits::default()).unwrap();
        assert_eq!((rgb.width(), rgb.height()), (2, 4), "orientation 6 turns 4x2 into 2x4");
        // Rotating 90 degrees clockwise moves the top-left red pixel to the top-right.
        assert!(rgb.get_pixel(1, 0)[0] > 200, "{:?}", rgb.get_pixel(1, 0));
    }

    fn crc32(data: &[u8]) -> u32 {
        let mut c = 0xffff_ffffu32;
        for &b in data {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 { 0xedb8_8320 ^ (c >> 1) } else { c >> 1 };
            }
        }
        !c
    }
}
