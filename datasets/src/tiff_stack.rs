//! Multi-page grey-level TIFF stacks: an incremental writer (a crash leaves every page written
//! so far readable: each page's directory is complete when `push` returns) and a reader that
//! doubles as a replay [`FrameSource`].

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use magservo_core::{Frame, FrameSource, SourceError};
use tiff::decoder::{Decoder, DecodingResult, Limits};
use tiff::encoder::{colortype, TiffEncoder};

use crate::DatasetError;

fn io_err(path: &Path, source: std::io::Error) -> DatasetError {
    DatasetError::Io {
        path: path.display().to_string(),
        error: source,
    }
}

fn tiff_err(path: &Path, page: usize, e: impl std::fmt::Display) -> DatasetError {
    DatasetError::Tiff {
        path: path.display().to_string(),
        page,
        reason: e.to_string(),
    }
}

/// Writes frames as pages of one grey TIFF file: 8-bit pages for frames of 8 bits or fewer,
/// 16-bit pages otherwise.
pub struct TiffStackWriter {
    path: PathBuf,
    // Unbuffered on purpose: every page is on disk (in the OS) when `push` returns.
    encoder: TiffEncoder<File>,
    size: Option<(usize, usize)>,
    pages: usize,
}

impl std::fmt::Debug for TiffStackWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TiffStackWriter")
            .field("path", &self.path)
            .field("pages", &self.pages)
            .finish()
    }
}

impl TiffStackWriter {
    /// Create (truncate) `path`.
    pub fn create(path: &Path) -> Result<Self, DatasetError> {
        let file = File::create(path).map_err(|e| io_err(path, e))?;
        let encoder = TiffEncoder::new(file).map_err(|e| tiff_err(path, 0, e))?;
        Ok(Self {
            path: path.to_path_buf(),
            encoder,
            size: None,
            pages: 0,
        })
    }

    /// Append one frame as a page. All pages must have the same size.
    pub fn push(&mut self, frame: &Frame) -> Result<(), DatasetError> {
        let size = (frame.width, frame.height);
        if *self.size.get_or_insert(size) != size {
            return Err(DatasetError::Frame {
                index: frame.index,
                reason: format!(
                    "{}x{} does not match the stack's {:?} in {}",
                    frame.width,
                    frame.height,
                    self.size,
                    self.path.display()
                ),
            });
        }
        let (w, h) = (frame.width as u32, frame.height as u32);
        let written = if frame.bit_depth <= 8 {
            // 8-bit frames as 8-bit pages (values above 255 are clipped).
            let bytes: Vec<u8> = frame.pixels.iter().map(|&p| p.min(255) as u8).collect();
            self.encoder.write_image::<colortype::Gray8>(w, h, &bytes)
        } else {
            self.encoder
                .write_image::<colortype::Gray16>(w, h, &frame.pixels)
        };
        written.map_err(|e| tiff_err(&self.path, self.pages, e))?;
        self.pages += 1;
        Ok(())
    }

    /// Pages written so far.
    pub fn pages(&self) -> usize {
        self.pages
    }
}

/// One page of a stack: its index and its frame, or why it could not be decoded.
pub type Page = (usize, Result<Frame, DatasetError>);

/// Largest page the reader decodes, pixels (2²⁵ = 33.5 Mpx, e.g. 8192×4096): a header
/// declaring more is refused before anything is allocated. Decoding such a page takes about
/// 20 bytes per pixel at its peak (the samples, their conversion and the frame).
pub const MAX_PAGE_PIXELS: u64 = 1 << 25;
/// Most pixels [`TiffStackSource::read_all`] holds in memory at once, all pages together
/// (2³⁰ px, 2 GiB of 16-bit frames): a longer stack is refused with its page count.
pub const MAX_STACK_PIXELS: u64 = 1 << 30;
/// Most pages the reader follows in one file: a page chain longer than this is refused (the
/// decoder detects cycles; this bounds a chain of millions of tiny pages).
pub const MAX_PAGES: usize = 10_000_000;

/// The decoder's own limits: one page's decoded samples (as f64 RGBA at most), the page's
/// tag values (strip tables of a tall page) and the decoder's intermediate buffers.
fn decoder_limits() -> Limits {
    let mut l = Limits::default();
    l.decoding_buffer_size = (MAX_PAGE_PIXELS * 4 * 8) as usize;
    l.ifd_value_size = 64 << 20;
    l.intermediate_buffer_size = 256 << 20;
    l
}

/// Most directories [`find_cycle`] follows (2²⁰: 16 MiB of offsets at most).
const CYCLE_SCAN_PAGES: usize = 1 << 20;

/// Where a TIFF's page chain loops back: the "next directory" link of page `page` points at
/// the directory of the earlier page `to`; the link's 4 (TIFF) or 8 (BigTIFF) bytes start at
/// file offset `at`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct CycleLink {
    page: usize,
    to: usize,
    at: u64,
    len: u64,
}

/// Follow the page chain of the TIFF `r` through the directories' entry counts and links alone
/// (no tag is read) and find a link back to an earlier directory. `None` when the chain ends,
/// or when it cannot be followed (the decoder then reports what is wrong). At most
/// [`CYCLE_SCAN_PAGES`] directories are followed (a longer chain's cycle is left to the
/// decoder, which refuses the page that closes it).
fn find_cycle(r: &mut (impl Read + Seek)) -> Option<CycleLink> {
    let mut head = [0u8; 16];
    r.seek(SeekFrom::Start(0)).ok()?;
    r.read_exact(&mut head[..8]).ok()?;
    let le = match &head[..2] {
        b"II" => true,
        b"MM" => false,
        _ => return None,
    };
    let uint = |b: &[u8]| -> u64 {
        let fold = |a: u64, x: &u8| (a << 8) | u64::from(*x);
        if le {
            b.iter().rev().fold(0, fold)
        } else {
            b.iter().fold(0, fold)
        }
    };
    let (big, mut off) = match uint(&head[2..4]) {
        42 => (false, uint(&head[4..8])),
        43 => {
            r.read_exact(&mut head[8..16]).ok()?;
            (true, uint(&head[8..16]))
        }
        _ => return None,
    };
    // Bytes of a directory's entry count, of one entry and of its link to the next.
    let (count_len, entry_len, link_len) = if big { (8, 20, 8) } else { (2, 12, 4) };
    let mut seen: std::collections::HashMap<u64, usize> = std::collections::HashMap::new();
    let mut buf = [0u8; 8];
    for page in 0..CYCLE_SCAN_PAGES {
        if off == 0 {
            return None;
        }
        seen.insert(off, page);
        r.seek(SeekFrom::Start(off)).ok()?;
        r.read_exact(&mut buf[..count_len]).ok()?;
        let n = uint(&buf[..count_len]);
        let at = off
            .checked_add(count_len as u64)?
            .checked_add(n.checked_mul(entry_len)?)?;
        r.seek(SeekFrom::Start(at)).ok()?;
        r.read_exact(&mut buf[..link_len]).ok()?;
        let next = uint(&buf[..link_len]);
        if let Some(&to) = seen.get(&next) {
            return Some(CycleLink {
                page,
                to,
                at,
                len: link_len as u64,
            });
        }
        off = next;
    }
    None
}

/// A reader that reads zeros in place of a [`CycleLink`]'s bytes: the decoder sees the page
/// chain end at the page that closed the cycle, so that page is read too.
struct CutCycle<R> {
    inner: R,
    pos: u64,
    cut: Option<CycleLink>,
}

impl<R: Read> Read for CutCycle<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        if let Some(c) = self.cut {
            let (lo, hi) = (self.pos, self.pos + n as u64);
            let (a, b) = (c.at.max(lo), (c.at + c.len).min(hi));
            if a < b {
                buf[(a - lo) as usize..(b - lo) as usize].fill(0);
            }
        }
        self.pos += n as u64;
        Ok(n)
    }
}

impl<R: Seek> Seek for CutCycle<R> {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        self.pos = self.inner.seek(to)?;
        Ok(self.pos)
    }
}

/// The stack's file reader, with a directory cycle cut after the page that closes it.
type StackReader = CutCycle<BufReader<File>>;

/// A decoder of `path` at its first page, with [`decoder_limits`], and the cycle of its page
/// chain if it has one (cut: the decoder ends at the page that closes it).
fn open_decoder(path: &Path) -> Result<(Decoder<StackReader>, Option<CycleLink>), DatasetError> {
    let mut file = File::open(path).map_err(|e| io_err(path, e))?;
    // Unbuffered: a few bytes per page, each after a seek.
    let cut = find_cycle(&mut file);
    file.seek(SeekFrom::Start(0)).map_err(|e| io_err(path, e))?;
    let reader = CutCycle {
        inner: BufReader::new(file),
        pos: 0,
        cut,
    };
    let dec = Decoder::new(reader)
        .map_err(|e| tiff_err(path, 0, e))?
        .with_limits(decoder_limits());
    Ok((dec, cut))
}

/// The error reported after the last page when the page chain loops back.
fn cycle_err(path: &Path, c: CycleLink) -> DatasetError {
    tiff_err(
        path,
        c.page + 1,
        format!(
            "the page chain loops back from page {} to page {} (a directory cycle): \
             pages 0 to {} were read, nothing after",
            c.page, c.to, c.page
        ),
    )
}

/// Reads a multi-page TIFF page by page: grey (8 or 16 bit as they are), RGB/RGBA (to
/// luminance), 32-bit integer and float pages (scaled per page onto 16 bit).
pub struct TiffStackSource {
    path: PathBuf,
    decoder: Option<Decoder<StackReader>>,
    /// The page chain's cycle, reported once its last page is read.
    cycle: Option<CycleLink>,
    page: usize,
    frame_period_s: f64,
    /// The reason the page chain ends after the last good page: reported on the next read,
    /// so that the good page before a broken link is not lost.
    broken: Option<DatasetError>,
}

impl std::fmt::Debug for TiffStackSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TiffStackSource")
            .field("path", &self.path)
            .field("page", &self.page)
            .finish()
    }
}

impl TiffStackSource {
    /// Open `path`; frames are stamped `page * frame_period_s`.
    pub fn open(path: &Path, frame_period_s: f64) -> Result<Self, DatasetError> {
        let (decoder, cycle) = open_decoder(path)?;
        Ok(Self {
            path: path.to_path_buf(),
            decoder: Some(decoder),
            cycle,
            page: 0,
            frame_period_s,
            broken: None,
        })
    }

    /// The page chain ended after the current page: no further page; a cycle that was cut
    /// there is reported by the next read.
    fn end_of_chain(&mut self) {
        self.decoder = None;
        self.broken = self.cycle.take().map(|c| cycle_err(&self.path, c));
    }

    fn read_page(&mut self) -> Result<Option<Frame>, DatasetError> {
        if let Some(e) = self.broken.take() {
            return Err(e);
        }
        let Some(dec) = self.decoder.as_mut() else {
            return Ok(None);
        };
        let page = self.page;
        if page >= MAX_PAGES {
            self.decoder = None;
            return Err(tiff_err(
                &self.path,
                page,
                format!("more than {MAX_PAGES} pages: refused"),
            ));
        }
        let (w, h) = dec
            .dimensions()
            .map_err(|e| tiff_err(&self.path, page, e))?;
        let pixels = u64::from(w) * u64::from(h);
        if pixels == 0 || pixels > MAX_PAGE_PIXELS {
            return Err(tiff_err(
                &self.path,
                page,
                format!("{w}x{h} pixels: pages of 1 to {MAX_PAGE_PIXELS} pixels are read"),
            ));
        }
        let colour = dec.colortype().map_err(|e| tiff_err(&self.path, page, e))?;
        let (channels, bits) = match colour {
            tiff::ColorType::Gray(b) => (1, b),
            tiff::ColorType::GrayA(b) => (2, b),
            tiff::ColorType::RGB(b) => (3, b),
            tiff::ColorType::RGBA(b) => (4, b),
            other => {
                return Err(tiff_err(
                    &self.path,
                    page,
                    format!("colour type {other:?} is not supported (grey, grey+alpha, RGB, RGBA)"),
                ))
            }
        };
        if !matches!(bits, 8 | 16 | 32 | 64) {
            return Err(tiff_err(
                &self.path,
                page,
                format!(
                    "{bits}-bit samples are not supported (8, 16 or 32-bit integers, 32 or \
                     64-bit floats)"
                ),
            ));
        }
        let (values, depth, integer): (Vec<f64>, u8, bool) = match dec
            .read_image()
            .map_err(|e| tiff_err(&self.path, page, e))?
        {
            DecodingResult::U8(v) => (v.into_iter().map(f64::from).collect(), 8, true),
            DecodingResult::U16(v) => (v.into_iter().map(f64::from).collect(), 16, true),
            DecodingResult::U32(v) => (v.into_iter().map(f64::from).collect(), 32, false),
            DecodingResult::I16(v) => (v.into_iter().map(f64::from).collect(), 16, false),
            DecodingResult::I32(v) => (v.into_iter().map(f64::from).collect(), 32, false),
            DecodingResult::F32(v) => (v.into_iter().map(f64::from).collect(), 32, false),
            DecodingResult::F64(v) => (v, 64, false),
            _ => {
                return Err(tiff_err(
                    &self.path,
                    page,
                    "sample format not supported (8/16/32-bit integers, 32/64-bit floats)",
                ))
            }
        };
        let n = (w as usize) * (h as usize);
        if values.len() < n * channels {
            // A (3, rows, cols) array saved as one RGB page of separate planes (tifffile's
            // guess for three frames) decodes to one plane.
            let why = if channels > 1 && values.len() >= n {
                format!(
                    "{channels} colour channels in separate planes (PlanarConfiguration 2) are not \
                     read; save the frames as grey pages (tifffile: photometric='minisblack')"
                )
            } else {
                "truncated page".to_string()
            };
            return Err(tiff_err(&self.path, page, why));
        }
        // Colour to luminance (Rec. 601), alpha dropped.
        let grey: Vec<f64> = (0..n)
            .map(|p| match channels {
                1 | 2 => values[p * channels],
                _ => {
                    let c = &values[p * channels..p * channels + 3];
                    0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]
                }
            })
            .collect();
        // 8- and 16-bit pages keep their values; wider, signed or float pages are scaled
        // linearly from their own minimum..maximum onto 0..65535 (gain and offset drop out of
        // the tracker's fits).
        let (pixels, depth): (Vec<u16>, u8) = if integer {
            (grey.iter().map(|&v| v.round() as u16).collect(), depth)
        } else {
            let lo = grey
                .iter()
                .cloned()
                .filter(|v| v.is_finite())
                .fold(f64::MAX, f64::min);
            let hi = grey
                .iter()
                .cloned()
                .filter(|v| v.is_finite())
                .fold(f64::MIN, f64::max);
            let span = if hi > lo { hi - lo } else { 1.0 };
            (
                grey.iter()
                    .map(|&v| {
                        if v.is_finite() {
                            ((v - lo) / span * 65535.0).round() as u16
                        } else {
                            0
                        }
                    })
                    .collect(),
                16,
            )
        };
        let frame = Frame::new(
            page as u64,
            page as f64 * self.frame_period_s,
            w as usize,
            h as usize,
            depth,
            pixels,
        )
        .map_err(|e| tiff_err(&self.path, page, e))?;
        self.page += 1;
        if dec.more_images() {
            // A broken link after a good page: keep the page, report the break next time.
            if let Err(e) = dec.next_image() {
                self.broken = Some(tiff_err(&self.path, page + 1, e));
                self.decoder = None;
            }
        } else {
            self.end_of_chain();
        }
        Ok(Some(frame))
    }

    /// The next page, tolerating a corrupt one: `Ok(Some((page, Err(e))))` reports a page that
    /// could not be decoded and moves past it when the file's page chain allows;
    /// `Ok(None)` at the end; `Err` when the chain itself is broken (nothing further readable).
    pub fn next_page(&mut self) -> Result<Option<Page>, DatasetError> {
        if let Some(e) = self.broken.take() {
            return Err(e);
        }
        if self.decoder.is_none() {
            return Ok(None);
        }
        let page = self.page;
        match self.read_page() {
            Ok(Some(f)) => Ok(Some((page, Ok(f)))),
            Ok(None) => Ok(None),
            Err(e) => {
                // Skip the broken page if another follows.
                let Some(dec) = self.decoder.as_mut() else {
                    return Ok(Some((page, Err(e))));
                };
                self.page += 1;
                if dec.more_images() {
                    if let Err(e2) = dec.next_image() {
                        self.decoder = None;
                        return Err(tiff_err(&self.path, page + 1, e2));
                    }
                } else {
                    self.end_of_chain();
                }
                Ok(Some((page, Err(e))))
            }
        }
    }

    /// Pages in `path`, counted by following its page chain without decoding a pixel; the
    /// count stops at the chain's end or its first broken link (the pages [`Self::next_page`]
    /// yields, good or corrupt, before it reports the break).
    pub fn count_pages(path: &Path) -> Result<usize, DatasetError> {
        let (mut dec, _) = open_decoder(path)?;
        let mut n = 1;
        while n < MAX_PAGES && dec.more_images() && dec.next_image().is_ok() {
            n += 1;
        }
        Ok(n)
    }

    /// Read every page of `path`; an unreadable page or a broken page chain is an error
    /// naming the page, and a stack of more than [`MAX_STACK_PIXELS`] is refused.
    pub fn read_all(path: &Path) -> Result<Vec<Frame>, DatasetError> {
        let mut src = Self::open(path, 0.0)?;
        let mut frames = Vec::new();
        let mut pixels = 0u64;
        while let Some(f) = src.read_page()? {
            pixels += (f.width * f.height) as u64;
            if pixels > MAX_STACK_PIXELS {
                return Err(tiff_err(
                    path,
                    frames.len(),
                    format!(
                        "the stack holds more than {MAX_STACK_PIXELS} pixels up to this page: \
                         too large to read at once"
                    ),
                ));
            }
            frames.push(f);
        }
        Ok(frames)
    }
}

impl FrameSource for TiffStackSource {
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        self.read_page().map_err(|e| {
            // The decoder cannot skip a broken page reliably: the stream ends here.
            self.decoder = None;
            SourceError::Failed(e.to_string())
        })
    }
}

/// A classic little-endian TIFF with one grey page whose header declares `w`×`h` pixels of
/// `bits` bits but holds 16 bytes of data: hostile input for the reader's tests (a huge or
/// empty page, an unsupported depth), here and in the binary's.
#[doc(hidden)]
pub fn lying_tiff(w: u32, h: u32, bits: u16) -> Vec<u8> {
    let mut b = b"II*\0".to_vec();
    b.extend_from_slice(&8u32.to_le_bytes());
    let entries: [(u16, u16, u32); 8] = [
        (256, 4, w),                  // ImageWidth
        (257, 4, h),                  // ImageLength
        (258, 3, u32::from(bits)),    // BitsPerSample
        (259, 3, 1),                  // no compression
        (262, 3, 1),                  // black is zero
        (273, 4, 8 + 2 + 8 * 12 + 4), // StripOffsets
        (278, 4, h),                  // RowsPerStrip
        (279, 4, 16),                 // StripByteCounts
    ];
    b.extend_from_slice(&(entries.len() as u16).to_le_bytes());
    for (tag, ty, v) in entries {
        b.extend_from_slice(&tag.to_le_bytes());
        b.extend_from_slice(&ty.to_le_bytes());
        b.extend_from_slice(&1u32.to_le_bytes());
        if ty == 3 {
            b.extend_from_slice(&(v as u16).to_le_bytes());
            b.extend_from_slice(&[0, 0]);
        } else {
            b.extend_from_slice(&v.to_le_bytes());
        }
    }
    b.extend_from_slice(&0u32.to_le_bytes());
    b.extend_from_slice(&[7u8; 16]);
    b
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(i: u64, w: usize, h: usize) -> Frame {
        Frame::new(
            i,
            0.0,
            w,
            h,
            16,
            (0..w * h)
                .map(|p| (p as u16).wrapping_mul(7 + i as u16))
                .collect(),
        )
        .unwrap()
    }

    #[test]
    fn round_trip_non_square_pages() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.tif");
        let mut w = TiffStackWriter::create(&path).unwrap();
        for i in 0..3 {
            w.push(&frame(i, 5, 3)).unwrap();
        }
        assert!(w.push(&frame(3, 3, 5)).is_err());
        drop(w);
        let back = TiffStackSource::read_all(&path).unwrap();
        assert_eq!(back.len(), 3);
        for (i, f) in back.iter().enumerate() {
            assert_eq!(f.pixels, frame(i as u64, 5, 3).pixels);
            assert_eq!((f.width, f.height), (5, 3));
        }
    }

    #[test]
    fn pages_written_before_a_crash_stay_readable() {
        // Write two pages and "crash" (leak the writer without finishing): both pages read back.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("crash.tif");
        let mut w = TiffStackWriter::create(&path).unwrap();
        w.push(&frame(0, 4, 4)).unwrap();
        w.push(&frame(1, 4, 4)).unwrap();
        std::mem::forget(w);
        let back = TiffStackSource::read_all(&path).unwrap();
        assert_eq!(back.len(), 2);
    }

    #[test]
    fn rgb_and_float_pages_read_as_grey() {
        // Files as other software writes them: RGB 8-bit and 32-bit float grey.
        let dir = tempfile::tempdir().unwrap();
        let rgb = dir.path().join("rgb.tif");
        let mut e = TiffEncoder::new(File::create(&rgb).unwrap()).unwrap();
        let px: Vec<u8> = (0..6).flat_map(|i| [10 * i, 10 * i, 10 * i]).collect();
        e.write_image::<colortype::RGB8>(3, 2, &px).unwrap();
        drop(e);
        let f = &TiffStackSource::read_all(&rgb).unwrap()[0];
        assert_eq!((f.width, f.height, f.bit_depth), (3, 2, 8));
        assert_eq!(f.pixels, vec![0, 10, 20, 30, 40, 50]);
        let fl = dir.path().join("float.tif");
        let mut e = TiffEncoder::new(File::create(&fl).unwrap()).unwrap();
        let px: Vec<f32> = vec![0.5, 1.0, 1.5, 2.5];
        e.write_image::<colortype::Gray32Float>(2, 2, &px).unwrap();
        drop(e);
        let f = &TiffStackSource::read_all(&fl).unwrap()[0];
        assert_eq!(f.bit_depth, 16);
        assert_eq!(f.pixels, vec![0, 16384, 32768, 65535]);
    }

    /// Offsets of the page directories of a little-endian classic TIFF.
    fn ifd_offsets(b: &[u8]) -> Vec<usize> {
        let u32_at = |i: usize| u32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]) as usize;
        let mut out = Vec::new();
        let mut off = u32_at(4);
        while off != 0 && off + 2 <= b.len() {
            out.push(off);
            let n = u16::from_le_bytes([b[off], b[off + 1]]) as usize;
            off = u32_at(off + 2 + 12 * n);
        }
        out
    }

    fn three_pages(dir: &Path) -> (PathBuf, Vec<u8>) {
        let path = dir.join("s.tif");
        let mut w = TiffStackWriter::create(&path).unwrap();
        for i in 0..3 {
            w.push(&frame(i, 16, 16)).unwrap();
        }
        drop(w);
        let bytes = std::fs::read(&path).unwrap();
        (path, bytes)
    }

    #[test]
    fn a_truncated_stack_keeps_every_intact_page_and_names_the_broken_one() {
        let dir = tempfile::tempdir().unwrap();
        let (path, bytes) = three_pages(dir.path());
        let ifds = ifd_offsets(&bytes);
        assert_eq!(ifds.len(), 3);
        // Cut inside the third page's directory: pages 0 and 1 are intact.
        std::fs::write(&path, &bytes[..ifds[2] + 6]).unwrap();
        let mut src = TiffStackSource::open(&path, 0.0).unwrap();
        for want in 0..2 {
            let (i, f) = src.next_page().unwrap().unwrap();
            assert_eq!(i, want);
            assert_eq!(f.unwrap().pixels, frame(want as u64, 16, 16).pixels);
        }
        let err = src.next_page().unwrap_err().to_string();
        assert!(err.contains("page 2"), "{err}");
        assert!(src.next_page().unwrap().is_none());
        // The count without decoding agrees with what the reader yields.
        assert_eq!(TiffStackSource::count_pages(&path).unwrap(), 2);
        std::fs::write(&path, &bytes).unwrap();
        assert_eq!(TiffStackSource::count_pages(&path).unwrap(), 3);
        std::fs::write(&path, &bytes[..ifds[2] + 6]).unwrap();
        // read_all refuses the file, naming the page, rather than returning part of it.
        let err = TiffStackSource::read_all(&path).unwrap_err().to_string();
        assert!(err.contains("page 2"), "{err}");
    }

    #[test]
    fn a_directory_cycle_gives_every_page_then_an_error_naming_the_loop() {
        let dir = tempfile::tempdir().unwrap();
        let (path, clean) = three_pages(dir.path());
        let ifds = ifd_offsets(&clean);
        let n = u16::from_le_bytes([clean[ifds[2]], clean[ifds[2] + 1]]) as usize;
        let link = ifds[2] + 2 + 12 * n;
        // The third page's "next directory" back at the first, then at itself.
        for (to, to_page) in [(ifds[0], 0), (ifds[2], 2)] {
            let mut bytes = clean.clone();
            bytes[link..link + 4].copy_from_slice(&(to as u32).to_le_bytes());
            std::fs::write(&path, &bytes).unwrap();
            assert_eq!(TiffStackSource::count_pages(&path).unwrap(), 3);
            let mut src = TiffStackSource::open(&path, 0.0).unwrap();
            let mut good = Vec::new();
            let err = loop {
                match src.next_frame() {
                    Ok(Some(f)) => good.push(f),
                    Ok(None) => panic!("a cycle must not end the stack silently"),
                    Err(e) => break e.to_string(),
                }
            };
            assert_eq!(good.len(), 3, "every page, the one closing the cycle too");
            for (i, f) in good.iter().enumerate() {
                assert_eq!(f.pixels, frame(i as u64, 16, 16).pixels);
            }
            assert!(
                err.contains("page 3")
                    && err.contains("cycle")
                    && err.contains(&format!("page 2 to page {to_page}")),
                "{err}"
            );
            assert!(src.next_frame().unwrap().is_none());
            // read_all refuses the damaged file rather than returning it as whole.
            assert!(TiffStackSource::read_all(&path).is_err());
        }
    }

    #[test]
    fn huge_declared_pages_are_refused_before_allocating() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("huge.tif");
        for (w, h) in [(u32::MAX, u32::MAX), (100_000, 100_000), (0, 16)] {
            std::fs::write(&path, lying_tiff(w, h, 8)).unwrap();
            let err = TiffStackSource::read_all(&path).unwrap_err().to_string();
            // The decoder itself refuses a zero dimension ("invalid dimensions").
            assert!(
                err.contains("page 0") && (err.contains("pixels") || err.contains("dimensions")),
                "{w}x{h}: {err}"
            );
        }
        // The control: a 4x4 header with its 16 bytes reads.
        std::fs::write(&path, lying_tiff(4, 4, 8)).unwrap();
        assert_eq!(
            TiffStackSource::read_all(&path).unwrap()[0].pixels,
            vec![7; 16]
        );
    }

    #[test]
    fn one_bit_pages_are_named_as_unsupported_not_truncated() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bits.tif");
        std::fs::write(&path, lying_tiff(16, 8, 1)).unwrap();
        let err = TiffStackSource::read_all(&path).unwrap_err().to_string();
        assert!(err.contains("1-bit samples are not supported"), "{err}");
    }

    #[test]
    fn planar_colour_pages_are_named_not_called_truncated() {
        // 4x2 RGB, 8 bits, PlanarConfiguration 2: three strips, one per channel (what
        // tifffile writes for a (3, rows, cols) array unless told it is grey).
        let (w, h) = (4u32, 2u32);
        let n_entries = 10u32;
        let ifd_end = 8 + 2 + n_entries * 12 + 4;
        let (bits_at, offs_at, counts_at) = (ifd_end, ifd_end + 6, ifd_end + 18);
        let data_at = ifd_end + 30;
        let mut b = b"II*\0".to_vec();
        b.extend_from_slice(&8u32.to_le_bytes());
        let entries: [(u16, u16, u32, u32); 10] = [
            (256, 4, 1, w),
            (257, 4, 1, h),
            (258, 3, 3, bits_at),   // BitsPerSample 8, 8, 8 (at an offset)
            (259, 3, 1, 1),         // no compression
            (262, 3, 1, 2),         // RGB
            (273, 4, 3, offs_at),   // StripOffsets
            (277, 3, 1, 3),         // SamplesPerPixel
            (278, 4, 1, h),         // RowsPerStrip
            (279, 4, 3, counts_at), // StripByteCounts
            (284, 3, 1, 2),         // PlanarConfiguration: separate planes
        ];
        b.extend_from_slice(&(entries.len() as u16).to_le_bytes());
        for (tag, ty, count, v) in entries {
            b.extend_from_slice(&tag.to_le_bytes());
            b.extend_from_slice(&ty.to_le_bytes());
            b.extend_from_slice(&count.to_le_bytes());
            if ty == 3 && count == 1 {
                b.extend_from_slice(&(v as u16).to_le_bytes());
                b.extend_from_slice(&[0, 0]);
            } else {
                b.extend_from_slice(&v.to_le_bytes());
            }
        }
        b.extend_from_slice(&0u32.to_le_bytes());
        for _ in 0..3 {
            b.extend_from_slice(&8u16.to_le_bytes());
        }
        for k in 0..3 {
            b.extend_from_slice(&(data_at + k * w * h).to_le_bytes());
        }
        for _ in 0..3 {
            b.extend_from_slice(&(w * h).to_le_bytes());
        }
        b.extend((0..3 * w * h).map(|i| i as u8));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("planar.tif");
        std::fs::write(&path, b).unwrap();
        let err = TiffStackSource::read_all(&path).unwrap_err().to_string();
        assert!(err.contains("separate planes"), "{err}");
    }

    #[test]
    fn missing_file_names_the_path() {
        let err = TiffStackSource::open(Path::new("/nonexistent/x.tif"), 0.0).unwrap_err();
        assert!(err.to_string().contains("/nonexistent/x.tif"));
    }
}
