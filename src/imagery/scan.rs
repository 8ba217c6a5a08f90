//! Whether a baseline JPEG's entropy-coded data holds every block its header promises. The
//! Huffman codes are walked MCU by MCU (no dequantisation, no IDCT, no pixels): data that
//! ends, at a marker other than the restart due or at the end of the file, before the last
//! MCU of a scan is truncation, and so is a component that no scan reached. Decoders fill
//! such a gap with flat or grey blocks without an error (libjpeg warns, zune-jpeg is
//! silent), so a file cut short with an end-of-image marker appended would otherwise decode
//! as a photo. Progressive, arithmetic-coded and lossless JPEGs are not walked.

/// A canonical Huffman table (ITU T.81 Annex C), with an 8-bit lookup for short codes.
struct Table {
    /// Per code length 1..=16: the largest code (-1: none), and the index of its first
    /// value minus its first code.
    maxcode: [i32; 17],
    offset: [i32; 17],
    values: Vec<u8>,
    /// For each 8-bit prefix: (code length, value); length 0 when the code is longer.
    fast: [(u8, u8); 256],
}

impl Table {
    fn new(counts: &[u8], values: &[u8]) -> Table {
        let mut t = Table {
            maxcode: [-1; 17],
            offset: [0; 17],
            values: values.to_vec(),
            fast: [(0, 0); 256],
        };
        let (mut code, mut k) = (0i32, 0i32);
        for len in 1..=16 {
            let n = i32::from(counts[len - 1]);
            t.offset[len] = k - code;
            for i in 0..n {
                if len <= 8 {
                    let c = ((code + i) << (8 - len)) as usize;
                    let v = values.get((k + i) as usize).copied().unwrap_or(0);
                    for e in &mut t.fast[c..(c + (1 << (8 - len))).min(256)] {
                        *e = (len as u8, v);
                    }
                }
            }
            if n > 0 {
                t.maxcode[len] = code + n - 1;
            }
            code = (code + n) << 1;
            k += n;
        }
        t
    }
}

/// Entropy-coded bits with byte stuffing removed, up to the next marker.
struct Bits<'a> {
    b: &'a [u8],
    /// Next byte to load; at a marker's FF once `ended`.
    pos: usize,
    acc: u64,
    n: u32,
    ended: bool,
}

impl Bits<'_> {
    fn fill(&mut self) {
        while self.n <= 56 && !self.ended {
            match (self.b.get(self.pos), self.b.get(self.pos + 1)) {
                (Some(0xFF), Some(0x00)) => {
                    self.push(0xFF);
                    self.pos += 2;
                }
                (Some(0xFF), _) | (None, _) => self.ended = true,
                (Some(&x), _) => {
                    self.push(x);
                    self.pos += 1;
                }
            }
        }
    }

    fn push(&mut self, x: u8) {
        self.acc |= u64::from(x) << (56 - self.n);
        self.n += 8;
    }

    /// At least `k` bits buffered, when the data has them (a refill loads up to 7 bytes,
    /// so most calls only compare).
    #[inline]
    fn ensure(&mut self, k: u32) {
        if self.n < k {
            self.fill();
        }
    }

    #[inline]
    fn skip(&mut self, k: u32) -> Option<()> {
        self.ensure(k);
        if k > self.n {
            return None;
        }
        self.acc <<= k;
        self.n -= k;
        Some(())
    }

    /// The next Huffman-coded value; None when the data ends first.
    #[inline]
    fn decode(&mut self, t: &Table) -> Option<u8> {
        self.ensure(16);
        let (len, v) = t.fast[(self.acc >> 56) as usize];
        let len = u32::from(len);
        if len > 0 && len <= self.n {
            self.acc <<= len;
            self.n -= len;
            return Some(v);
        }
        for len in 1..=16u32 {
            if len > self.n {
                return None;
            }
            let code = (self.acc >> (64 - len)) as i32;
            if code <= t.maxcode[len as usize] {
                let i = (code + t.offset[len as usize]) as usize;
                self.skip(len)?;
                return t.values.get(i).copied();
            }
        }
        None // not a code of this table: corrupt data
    }

    /// Past the restart marker due here, if it is one.
    fn restart(&mut self) -> bool {
        self.fill();
        let rst = self.ended && matches!(self.b.get(self.pos + 1), Some(0xD0..=0xD7));
        if rst {
            self.pos += 2;
            (self.acc, self.n, self.ended) = (0, 0, false);
        }
        rst
    }
}

#[derive(Clone, Copy, Default)]
struct Component {
    id: u8,
    h: usize,
    v: usize,
    scanned: bool,
}

#[derive(Default)]
struct Frame {
    width: usize,
    height: usize,
    components: Vec<Component>,
}

const TRUNCATED: &str = "is truncated: its scan data ends before the last block";

/// Ok when every scan of a baseline JPEG `b` holds all its blocks (and for JPEGs that are
/// not walked); the reason otherwise.
pub fn check(b: &[u8]) -> Result<(), String> {
    let mut frame: Option<Frame> = None;
    let (mut dc, mut ac) = (
        <[Option<Table>; 4]>::default(),
        <[Option<Table>; 4]>::default(),
    );
    let mut interval = 0usize;
    let mut i = 2;
    loop {
        match (b.get(i), b.get(i + 1)) {
            (Some(0xFF), Some(0xFF)) => i += 1,
            (Some(0xFF), Some(0xD9)) => break,
            (Some(0xFF), Some(0x01 | 0xD0..=0xD8)) => i += 2,
            (Some(0xFF), Some(&m)) => {
                let len = segment_len(b, i).ok_or(TRUNCATED)?;
                let seg = &b[i + 4..i + 2 + len];
                match m {
                    0xC0 | 0xC1 => {
                        frame = Some(parse_frame(seg).ok_or("has a corrupt frame header")?)
                    }
                    0xC2 | 0xC3 | 0xC5..=0xC7 | 0xC9..=0xCB | 0xCD..=0xCF => return Ok(()),
                    0xC4 => {
                        parse_tables(seg, &mut dc, &mut ac).ok_or("has a corrupt Huffman table")?
                    }
                    0xDD if seg.len() >= 2 => {
                        interval = usize::from(u16::from_be_bytes([seg[0], seg[1]]))
                    }
                    0xDA => {
                        let f = frame.as_mut().ok_or("has a scan before its frame header")?;
                        i = scan(b, i + 2 + len, seg, f, &dc, &ac, interval)?;
                        continue;
                    }
                    _ => {}
                }
                i += 2 + len;
            }
            _ => return Err(TRUNCATED.into()),
        }
    }
    match frame {
        Some(f) if f.components.iter().any(|c| !c.scanned) => Err(TRUNCATED.into()),
        _ => Ok(()),
    }
}

/// The length field of the marker segment at `i`, when the whole segment is there.
fn segment_len(b: &[u8], i: usize) -> Option<usize> {
    let len = usize::from(u16::from_be_bytes([*b.get(i + 2)?, *b.get(i + 3)?]));
    (len >= 2 && i + 2 + len <= b.len()).then_some(len)
}

fn parse_frame(seg: &[u8]) -> Option<Frame> {
    let height = usize::from(u16::from_be_bytes([*seg.get(1)?, *seg.get(2)?]));
    let width = usize::from(u16::from_be_bytes([*seg.get(3)?, *seg.get(4)?]));
    let n = usize::from(*seg.get(5)?);
    let components = (0..n)
        .map(|k| {
            let c = seg.get(6 + 3 * k..9 + 3 * k)?;
            let (h, v) = (usize::from(c[1] >> 4), usize::from(c[1] & 15));
            ((1..=4).contains(&h) && (1..=4).contains(&v)).then_some(Component {
                id: c[0],
                h,
                v,
                scanned: false,
            })
        })
        .collect::<Option<Vec<_>>>()?;
    (width > 0 && !components.is_empty()).then_some(Frame {
        width,
        height,
        components,
    })
}

fn parse_tables(
    mut seg: &[u8],
    dc: &mut [Option<Table>; 4],
    ac: &mut [Option<Table>; 4],
) -> Option<()> {
    while !seg.is_empty() {
        let (class, id) = (seg[0] >> 4, usize::from(seg[0] & 15));
        let counts = seg.get(1..17)?;
        let n: usize = counts.iter().map(|&c| usize::from(c)).sum();
        let values = seg.get(17..17 + n)?;
        let slot = match class {
            0 => dc.get_mut(id)?,
            1 => ac.get_mut(id)?,
            _ => return None,
        };
        *slot = Some(Table::new(counts, values));
        seg = &seg[17 + n..];
    }
    Some(())
}

/// Walks the scan whose header is `seg` and whose data starts at `start`; returns where
/// its data ended (the next marker).
fn scan(
    b: &[u8],
    start: usize,
    seg: &[u8],
    f: &mut Frame,
    dc: &[Option<Table>; 4],
    ac: &[Option<Table>; 4],
    interval: usize,
) -> Result<usize, String> {
    let corrupt = || "has a corrupt scan header".to_string();
    let n = usize::from(*seg.first().ok_or_else(corrupt)?);
    let (hmax, vmax) = f
        .components
        .iter()
        .fold((1, 1), |(h, v), c| (h.max(c.h), v.max(c.v)));
    // Per scan component: (blocks per MCU, DC table, AC table).
    let mut parts = Vec::new();
    for k in 0..n {
        let s = seg.get(1 + 2 * k..3 + 2 * k).ok_or_else(corrupt)?;
        let c = f
            .components
            .iter_mut()
            .find(|c| c.id == s[0])
            .ok_or_else(corrupt)?;
        c.scanned = true;
        let d = dc.get(usize::from(s[1] >> 4)).and_then(Option::as_ref);
        let a = ac.get(usize::from(s[1] & 15)).and_then(Option::as_ref);
        let blocks = if n == 1 { 1 } else { c.h * c.v };
        parts.push((blocks, d.ok_or_else(corrupt)?, a.ok_or_else(corrupt)?, *c));
    }
    let mcus = if n == 1 {
        let c = parts[0].3;
        let w = (f.width * c.h).div_ceil(hmax);
        let h = (f.height * c.v).div_ceil(vmax);
        w.div_ceil(8) * h.div_ceil(8)
    } else {
        f.width.div_ceil(8 * hmax) * f.height.div_ceil(8 * vmax)
    };
    let mut bits = Bits {
        b,
        pos: start,
        acc: 0,
        n: 0,
        ended: false,
    };
    for m in 0..mcus {
        if interval > 0 && m > 0 && m % interval == 0 && !bits.restart() {
            return Err(TRUNCATED.into());
        }
        for &(blocks, d, a, _) in &parts {
            for _ in 0..blocks {
                block(&mut bits, d, a).ok_or(TRUNCATED)?;
            }
        }
    }
    // Past any bytes left before the next marker (a decoder ignores them too).
    let mut i = bits.pos;
    let at_marker = |i: usize| b[i] == 0xFF && !matches!(b[i + 1], 0x00 | 0xD0..=0xD7);
    while i + 1 < b.len() && !at_marker(i) {
        i += 1;
    }
    Ok(i)
}

/// One 8x8 block's codes: the DC difference, then the AC run/size pairs up to EOB.
fn block(bits: &mut Bits, dc: &Table, ac: &Table) -> Option<()> {
    let s = bits.decode(dc)?;
    bits.skip(u32::from(s))?;
    let mut k = 1;
    while k < 64 {
        let rs = bits.decode(ac)?;
        let (run, size) = (usize::from(rs >> 4), u32::from(rs & 15));
        if size == 0 {
            if run != 15 {
                break;
            }
            k += 16;
            continue;
        }
        bits.skip(size)?;
        k += run + 1;
    }
    Some(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use jpeg_encoder::{ColorType, Encoder, SamplingFactor};

    fn pixels(w: usize, h: usize, channels: usize) -> Vec<u8> {
        (0..w * h * channels)
            .map(|i| ((i as u32).wrapping_mul(2_654_435_761) >> 11) as u8 ^ (i / 97) as u8)
            .collect()
    }

    /// JPEGs of odd sizes in every layout the walk must get right.
    fn layouts() -> Vec<(String, Vec<u8>)> {
        let mut out = Vec::new();
        let samplings = [
            SamplingFactor::F_1_1,
            SamplingFactor::F_2_1,
            SamplingFactor::F_2_2,
            SamplingFactor::F_1_2,
        ];
        for s in samplings {
            for restart in [0u16, 1, 7] {
                for (w, h) in [(203, 117), (64, 48), (9, 300)] {
                    let mut v = Vec::new();
                    let mut e = Encoder::new(&mut v, 85);
                    e.set_sampling_factor(s);
                    e.set_restart_interval(restart);
                    e.encode(&pixels(w, h, 3), w as u16, h as u16, ColorType::Rgb)
                        .unwrap();
                    out.push((format!("{s:?} restart {restart} {w}x{h}"), v));
                }
            }
        }
        let mut v = Vec::new();
        Encoder::new(&mut v, 90)
            .encode(&pixels(77, 51, 1), 77, 51, ColorType::Luma)
            .unwrap();
        out.push(("grey".into(), v));
        out
    }

    #[test]
    fn whole_jpegs_pass_and_cut_ones_do_not() {
        for (name, jpeg) in layouts() {
            check(&jpeg).unwrap_or_else(|e| panic!("{name}: {e}"));
            let scan = jpeg.windows(2).position(|w| w == [0xFF, 0xDA]).unwrap();
            for cut in [0.3, 0.6, 0.9, 0.99] {
                let n = scan + 20 + ((jpeg.len() - scan - 22) as f64 * cut) as usize;
                let bad = [&jpeg[..n], &[0xFF, 0xD9]].concat();
                assert!(check(&bad).is_err(), "{name} cut at {cut}");
                assert!(check(&jpeg[..n]).is_err(), "{name} cut at {cut}, no EOI");
            }
        }
    }

    #[test]
    fn real_camera_photos_pass() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../shared/data/brighton_beach/drone");
        let photos = crate::imagery::files_with(&dir, &["jpg"]).unwrap();
        assert!(photos.len() >= 10, "{}", dir.display());
        for p in photos {
            let b = std::fs::read(&p).unwrap();
            check(&b).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            let n = b.len() / 2;
            assert!(
                check(&[&b[..n], &[0xFF, 0xD9]].concat()).is_err(),
                "{}",
                p.display()
            );
        }
    }

    #[test]
    fn progressive_jpegs_are_not_walked() {
        let mut v = Vec::new();
        let mut e = Encoder::new(&mut v, 85);
        e.set_progressive(true);
        e.encode(&pixels(64, 64, 3), 64, 64, ColorType::Rgb)
            .unwrap();
        check(&v).unwrap();
    }
}
