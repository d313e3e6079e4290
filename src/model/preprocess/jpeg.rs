//! Strict structural check of a JPEG before it is decoded.
//!
//! The decoder (zune-jpeg through the image crate) is lenient: a scan that
//! ends early, an unknown marker inside the entropy-coded data, or a frame
//! header larger than the scan is decoded anyway, the missing blocks filled
//! in. A client could then make the server decode (and pay for) a frame the
//! data does not hold. This walker refuses such files:
//!
//! - markers: SOI first; segments with in-bounds lengths; exactly one frame
//!   header, Huffman-coded baseline, extended or progressive (SOF0/1/2), with
//!   a non-zero height (no DNL); between segments only `FF` fill bytes; EOI
//!   ends the image (bytes after it are ignored);
//! - entropy-coded data: after `FF` only `00` (stuffing) or the expected
//!   restart marker RSTn; every scan is Huffman-decoded (symbols only, no
//!   IDCT) and must hold exactly the blocks the frame header declares: data
//!   ending before them is a short scan, data left over (whole bytes) is an
//!   error too, and so is an undefined Huffman table or an invalid code;
//! - completeness: a sequential frame codes every component once; a
//!   progressive one codes every coefficient of every component down to the
//!   last bit (successive approximation ends at Al = 0), in at most
//!   [`MAX_SCANS`] scans.
//!
//! The cost is one pass over the entropy-coded data with table lookups, a
//! small fraction of decoding, and memory of one `u64` per block for
//! progressive refinement scans; both are bounded by the pixel budget the
//! caller checks first.

/// `Err` says what is wrong and where (byte offset), for a 400 reply.
/// `width`×`height` is the size the decoder read from the header (already
/// within the caller's limits); the frame header found here must match it.
pub(super) fn check_structure(data: &[u8], width: u32, height: u32) -> Result<(), String> {
    Walker {
        data,
        pos: 0,
        size: (width as usize, height as usize),
    }
    .run()
}

/// Most scans per image. Each scan costs a pass over its blocks, so a
/// progressive file of many tiny refinement scans could otherwise cost
/// hundreds of passes; encoders write about 10 (libjpeg's progressive
/// default) and at most a few dozen.
const MAX_SCANS: usize = 64;

const SOI: u8 = 0xD8;
const EOI: u8 = 0xD9;
const SOS: u8 = 0xDA;
const DQT: u8 = 0xDB;
const DRI: u8 = 0xDD;
const DHT: u8 = 0xC4;
const COM: u8 = 0xFE;

fn is_rst(m: u8) -> bool {
    (0xD0..=0xD7).contains(&m)
}

fn is_app(m: u8) -> bool {
    (0xE0..=0xEF).contains(&m)
}

/// A frame component: id, sampling factors, and its block grid when coded
/// non-interleaved. Coefficients are tracked by their zig-zag index (the
/// order scans code them in), never in natural order.
#[derive(Clone, Copy)]
struct Component {
    id: u8,
    h: usize,
    v: usize,
    /// Blocks per row / column of this component when coded non-interleaved.
    bw: usize,
    bh: usize,
}

struct Frame {
    progressive: bool,
    width: usize,
    height: usize,
    comps: Vec<Component>,
    hmax: usize,
    vmax: usize,
}

/// A canonical Huffman table (JPEG Annex C / F.2.2.3).
#[derive(Clone)]
struct Huffman {
    /// Per code length 1..=16: largest code, or -1 when none has that length.
    maxcode: [i32; 17],
    mincode: [i32; 17],
    valptr: [usize; 17],
    values: Vec<u8>,
}

impl Huffman {
    fn parse(counts: &[u8; 16], values: &[u8]) -> Result<Self, String> {
        let mut maxcode = [-1i32; 17];
        let mut mincode = [0i32; 17];
        let mut valptr = [0usize; 17];
        let mut code: i32 = 0;
        let mut k = 0usize;
        for len in 1..=16 {
            let n = counts[len - 1] as usize;
            if n > 0 {
                valptr[len] = k;
                mincode[len] = code;
                code += n as i32;
                k += n;
                maxcode[len] = code - 1;
                if code > (1 << len) {
                    return Err("Huffman table has more codes than its lengths allow".into());
                }
            }
            code <<= 1;
        }
        Ok(Self {
            maxcode,
            mincode,
            valptr,
            values: values.to_vec(),
        })
    }
}

/// Reads the bits of one entropy-coded segment: stops at the first marker
/// (`FF` not followed by `00`) and never reads past it.
struct Bits<'a> {
    data: &'a [u8],
    pos: usize,
    /// MSB-aligned bit buffer holding `nbits` bits.
    acc: u64,
    nbits: u32,
    at_marker: bool,
}

const SHORT_SCAN: &str = "scan data ends before the blocks the frame header declares";

impl<'a> Bits<'a> {
    fn new(data: &'a [u8], pos: usize) -> Self {
        Self {
            data,
            pos,
            acc: 0,
            nbits: 0,
            at_marker: false,
        }
    }

    fn fill(&mut self) {
        while self.nbits <= 56 && !self.at_marker {
            let Some(&b) = self.data.get(self.pos) else {
                self.at_marker = true;
                break;
            };
            if b == 0xFF {
                if self.data.get(self.pos + 1) == Some(&0x00) {
                    self.pos += 2;
                } else {
                    self.at_marker = true;
                    break;
                }
            } else {
                self.pos += 1;
            }
            self.acc |= u64::from(b) << (56 - self.nbits);
            self.nbits += 8;
        }
    }

    /// The error for data that stops before the blocks are complete,
    /// naming what stopped it.
    fn short(&self) -> String {
        match (self.data.get(self.pos), self.data.get(self.pos + 1)) {
            (Some(_), Some(&m)) => format!(
                "{SHORT_SCAN}: marker FF {m:02X} at byte {} (a short scan or an invalid marker)",
                self.pos
            ),
            _ => format!("{SHORT_SCAN}: the file ends"),
        }
    }

    fn bits(&mut self, n: u32) -> Result<u32, String> {
        if n == 0 {
            return Ok(0);
        }
        if self.nbits < n {
            self.fill();
            if self.nbits < n {
                return Err(self.short());
            }
        }
        let v = (self.acc >> (64 - n)) as u32;
        self.acc <<= n;
        self.nbits -= n;
        Ok(v)
    }

    fn decode(&mut self, t: &Huffman) -> Result<u8, String> {
        if self.nbits < 16 {
            self.fill();
        }
        let peek = (self.acc >> 48) as i32;
        for len in 1..=16u32 {
            let code = peek >> (16 - len);
            if code <= t.maxcode[len as usize] {
                if len > self.nbits {
                    return Err(self.short());
                }
                self.acc <<= len;
                self.nbits -= len;
                return usize::try_from(code - t.mincode[len as usize])
                    .ok()
                    .and_then(|o| t.values.get(t.valptr[len as usize] + o))
                    .copied()
                    .ok_or_else(|| "Huffman table lacks a symbol".to_string());
            }
        }
        if self.nbits < 16 {
            Err(self.short())
        } else {
            Err(format!(
                "invalid Huffman code in scan data (near byte {})",
                self.pos
            ))
        }
    }

    /// Ends a restart interval or the scan: padding bits of the last byte
    /// are dropped, and a marker must follow at once. Returns its offset.
    fn finish(&mut self) -> Result<usize, String> {
        // Whole bytes still buffered (beyond the partial last one) are data
        // the frame header has no blocks for.
        if self.nbits >= 8 {
            return Err(format!(
                "scan data has bytes beyond the blocks the frame header declares (at byte {})",
                self.pos
            ));
        }
        // Drop the padding, then nothing but a marker may follow.
        self.acc = 0;
        self.nbits = 0;
        self.fill();
        if self.nbits > 0 || !self.at_marker || self.pos >= self.data.len() {
            return Err(if self.nbits > 0 {
                format!(
                    "scan data has bytes beyond the blocks the frame header declares (at byte {})",
                    self.pos
                )
            } else {
                "scan data runs to the end of the file without an end-of-image marker".to_string()
            });
        }
        Ok(self.pos)
    }
}

struct Walker<'a> {
    data: &'a [u8],
    pos: usize,
    size: (usize, usize),
}

/// Per-scan parameters from the SOS header.
struct Scan {
    comps: Vec<(usize, usize, usize)>, // (frame component index, DC table, AC table)
    ss: usize,
    se: usize,
    ah: u8,
    al: u8,
}

impl<'a> Walker<'a> {
    fn u8_at(&self, i: usize) -> Result<u8, String> {
        self.data
            .get(i)
            .copied()
            .ok_or_else(|| "JPEG ends inside a segment".to_string())
    }

    fn u16_at(&self, i: usize) -> Result<usize, String> {
        Ok(usize::from(self.u8_at(i)?) << 8 | usize::from(self.u8_at(i + 1)?))
    }

    /// The marker at `self.pos` (`FF`, fill `FF`s, code); anything else
    /// there is an error.
    fn marker(&mut self) -> Result<u8, String> {
        if self.u8_at(self.pos)? != 0xFF {
            return Err(format!(
                "expected a marker at byte {}, found {:#04x}",
                self.pos,
                self.u8_at(self.pos)?
            ));
        }
        while self.u8_at(self.pos)? == 0xFF {
            self.pos += 1;
        }
        let m = self.u8_at(self.pos)?;
        self.pos += 1;
        if m == 0x00 {
            return Err(format!("stray FF 00 at byte {}", self.pos - 2));
        }
        Ok(m)
    }

    /// The payload of the segment starting at `self.pos` (its length field
    /// included in the length), advancing past it.
    fn segment(&mut self) -> Result<&'a [u8], String> {
        let len = self.u16_at(self.pos)?;
        if len < 2 || self.pos + len > self.data.len() {
            return Err(format!(
                "segment at byte {} has length {len}, beyond the file",
                self.pos
            ));
        }
        let body = &self.data[self.pos + 2..self.pos + len];
        self.pos += len;
        Ok(body)
    }

    fn run(mut self) -> Result<(), String> {
        if !self.data.starts_with(&[0xFF, SOI]) {
            return Err("not a JPEG (no start-of-image marker)".into());
        }
        self.pos = 2;
        let mut frame: Option<Frame> = None;
        let mut dc: [Option<Huffman>; 4] = Default::default();
        let mut ac: [Option<Huffman>; 4] = Default::default();
        let mut restart = 0usize;
        // Sequential: scans per component. Progressive: per component, the
        // successive-approximation bit each coefficient is known down to
        // (-1: not coded yet).
        let mut coded: Vec<usize> = Vec::new();
        let mut coef_bits: Vec<[i8; 64]> = Vec::new();
        let mut nonzero: Vec<Vec<u64>> = Vec::new();
        let mut scans = 0;
        loop {
            let at = self.pos;
            let m = self.marker()?;
            match m {
                EOI => break,
                0xC0..=0xC2 => {
                    let body = self.segment()?;
                    if frame.is_some() {
                        return Err(format!("second frame header at byte {at}"));
                    }
                    let f = parse_frame(body, m == 0xC2)?;
                    if (f.width, f.height) != self.size {
                        return Err(format!(
                            "frame header at byte {at} declares {}x{}, not the {}x{} read first",
                            f.width, f.height, self.size.0, self.size.1
                        ));
                    }
                    coded = vec![0; f.comps.len()];
                    coef_bits = vec![[-1; 64]; f.comps.len()];
                    if f.progressive {
                        nonzero = f.comps.iter().map(|c| vec![0u64; c.bw * c.bh]).collect();
                    }
                    frame = Some(f);
                }
                DHT => {
                    let body = self.segment()?;
                    parse_dht(body, &mut dc, &mut ac)?;
                }
                DQT => {
                    let body = self.segment()?;
                    parse_dqt(body)?;
                }
                DRI => {
                    let body = self.segment()?;
                    if body.len() != 2 {
                        return Err("restart interval segment has a bad length".into());
                    }
                    restart = usize::from(body[0]) << 8 | usize::from(body[1]);
                }
                COM => {
                    self.segment()?;
                }
                m if is_app(m) => {
                    self.segment()?;
                }
                SOS => {
                    let Some(f) = frame.as_ref() else {
                        return Err(format!("scan at byte {at} before any frame header"));
                    };
                    scans += 1;
                    if scans > MAX_SCANS {
                        return Err(format!("JPEG has more than {MAX_SCANS} scans"));
                    }
                    let body = self.segment()?;
                    let scan = parse_scan(body, f)?;
                    for &(ci, _, _) in &scan.comps {
                        if f.progressive {
                            for k in scan.ss..=scan.se {
                                let known = coef_bits[ci][k];
                                let ok = if scan.ah == 0 {
                                    known < 0
                                } else {
                                    known == scan.ah as i8
                                };
                                if !ok || (scan.ss > 0 && coef_bits[ci][0] < 0) {
                                    return Err(format!(
                                        "progressive scan at byte {at} is out of sequence"
                                    ));
                                }
                                coef_bits[ci][k] = scan.al as i8;
                            }
                        } else {
                            coded[ci] += 1;
                        }
                    }
                    self.pos = check_scan(
                        self.data,
                        self.pos,
                        f,
                        &scan,
                        &dc,
                        &ac,
                        restart,
                        &mut nonzero,
                    )?;
                }
                0xC3 | 0xC5..=0xC7 | 0xC9..=0xCB | 0xCD..=0xCF => {
                    return Err(format!(
                        "unsupported JPEG process (marker FF {m:02X}); send baseline or progressive JPEG"
                    ))
                }
                _ => {
                    return Err(format!(
                        "marker FF {m:02X} at byte {at} is not valid here"
                    ))
                }
            }
        }
        let Some(f) = frame else {
            return Err("JPEG has no frame header".into());
        };
        if f.progressive {
            if coef_bits.iter().any(|c| c.iter().any(|&b| b != 0)) {
                return Err(
                    "progressive JPEG lacks scans (some coefficients are not fully coded)".into(),
                );
            }
        } else if coded.iter().any(|&n| n != 1) {
            return Err("JPEG does not code every component in exactly one scan".into());
        }
        Ok(())
    }
}

fn parse_frame(body: &[u8], progressive: bool) -> Result<Frame, String> {
    if body.len() < 6 {
        return Err("frame header is too short".into());
    }
    let precision = body[0];
    let height = usize::from(body[1]) << 8 | usize::from(body[2]);
    let width = usize::from(body[3]) << 8 | usize::from(body[4]);
    let n = usize::from(body[5]);
    if precision != 8 {
        return Err(format!("{precision}-bit JPEG is not supported; send 8-bit"));
    }
    if width == 0 || height == 0 {
        return Err("frame header declares a zero size (DNL is not supported)".into());
    }
    if !(1..=4).contains(&n) || body.len() != 6 + 3 * n {
        return Err("frame header has a bad component count".into());
    }
    let mut comps = Vec::with_capacity(n);
    for i in 0..n {
        let c = &body[6 + 3 * i..9 + 3 * i];
        let (h, v) = (usize::from(c[1] >> 4), usize::from(c[1] & 15));
        if !(1..=4).contains(&h) || !(1..=4).contains(&v) || c[2] > 3 {
            return Err("frame header has a bad sampling factor or table".into());
        }
        if comps.iter().any(|x: &Component| x.id == c[0]) {
            return Err("frame header repeats a component id".into());
        }
        comps.push(Component {
            id: c[0],
            h,
            v,
            bw: 0,
            bh: 0,
        });
    }
    let hmax = comps.iter().map(|c| c.h).max().unwrap_or(1);
    let vmax = comps.iter().map(|c| c.v).max().unwrap_or(1);
    for c in &mut comps {
        let cw = (width * c.h).div_ceil(hmax);
        let ch = (height * c.v).div_ceil(vmax);
        c.bw = cw.div_ceil(8);
        c.bh = ch.div_ceil(8);
    }
    Ok(Frame {
        progressive,
        width,
        height,
        comps,
        hmax,
        vmax,
    })
}

type Tables = [Option<Huffman>; 4];

fn parse_dht(mut body: &[u8], dc: &mut Tables, ac: &mut Tables) -> Result<(), String> {
    while !body.is_empty() {
        if body.len() < 17 {
            return Err("Huffman table segment is too short".into());
        }
        let (class, id) = (body[0] >> 4, usize::from(body[0] & 15));
        let mut counts = [0u8; 16];
        counts.copy_from_slice(&body[1..17]);
        let n: usize = counts.iter().map(|&c| usize::from(c)).sum();
        if class > 1 || id > 3 || n > 256 || body.len() < 17 + n {
            return Err("Huffman table segment is malformed".into());
        }
        let t = Huffman::parse(&counts, &body[17..17 + n])?;
        if class == 0 {
            dc[id] = Some(t);
        } else {
            ac[id] = Some(t);
        }
        body = &body[17 + n..];
    }
    Ok(())
}

fn parse_dqt(mut body: &[u8]) -> Result<(), String> {
    while let Some(&pq) = body.first() {
        let len = if pq >> 4 == 0 { 65 } else { 129 };
        if pq >> 4 > 1 || pq & 15 > 3 || body.len() < len {
            return Err("quantisation table segment is malformed".into());
        }
        body = &body[len..];
    }
    Ok(())
}

fn parse_scan(body: &[u8], f: &Frame) -> Result<Scan, String> {
    let n = usize::from(*body.first().ok_or("scan header is empty")?);
    if !(1..=4).contains(&n) || body.len() != 4 + 2 * n {
        return Err("scan header has a bad component count".into());
    }
    let mut comps = Vec::with_capacity(n);
    for i in 0..n {
        let (id, t) = (body[1 + 2 * i], body[2 + 2 * i]);
        let ci = f
            .comps
            .iter()
            .position(|c| c.id == id)
            .ok_or_else(|| format!("scan names component {id}, absent from the frame"))?;
        if comps.iter().any(|&(c, _, _)| c >= ci) {
            return Err("scan components are repeated or out of frame order".into());
        }
        let (td, ta) = (usize::from(t >> 4), usize::from(t & 15));
        if td > 3 || ta > 3 {
            return Err("scan names a Huffman table beyond 3".into());
        }
        comps.push((ci, td, ta));
    }
    let ss = usize::from(body[1 + 2 * n]);
    let se = usize::from(body[2 + 2 * n]);
    let (ah, al) = (body[3 + 2 * n] >> 4, body[3 + 2 * n] & 15);
    if f.progressive {
        let dc_ok = ss == 0 && se == 0;
        let ac_ok = ss >= 1 && ss <= se && se <= 63 && n == 1;
        if !(dc_ok || ac_ok) || al > 13 || (ah != 0 && ah != al + 1) {
            return Err("progressive scan has bad spectral or approximation parameters".into());
        }
    } else if ss != 0 || se != 63 || ah != 0 || al != 0 {
        return Err("sequential scan must code coefficients 0..63 at full precision".into());
    }
    let blocks: usize = comps
        .iter()
        .map(|&(ci, _, _)| f.comps[ci].h * f.comps[ci].v)
        .sum();
    if n > 1 && blocks > 10 {
        return Err("scan has more than 10 blocks per MCU".into());
    }
    Ok(Scan {
        comps,
        ss,
        se,
        ah,
        al,
    })
}

/// Huffman-decodes one scan starting at `pos` and returns the offset of the
/// marker that ends it.
#[allow(clippy::too_many_arguments)]
fn check_scan(
    data: &[u8],
    pos: usize,
    f: &Frame,
    scan: &Scan,
    dc: &Tables,
    ac: &Tables,
    restart: usize,
    nonzero: &mut [Vec<u64>],
) -> Result<usize, String> {
    let need_dc = scan.ss == 0 && scan.ah == 0;
    let need_ac = scan.se > 0;
    let mut tables = Vec::with_capacity(scan.comps.len());
    for &(ci, td, ta) in &scan.comps {
        let d = if need_dc {
            Some(
                dc[td]
                    .as_ref()
                    .ok_or("scan uses an undefined DC Huffman table")?,
            )
        } else {
            None
        };
        let a = if need_ac {
            Some(
                ac[ta]
                    .as_ref()
                    .ok_or("scan uses an undefined AC Huffman table")?,
            )
        } else {
            None
        };
        tables.push((ci, d, a));
    }
    // MCUs of the scan and the blocks of each: (table index, block index in
    // the component's grid, or None for padding blocks of interleaved MCUs).
    let interleaved = scan.comps.len() > 1;
    let (mcux, mcuy) = if interleaved {
        (f.width.div_ceil(8 * f.hmax), f.height.div_ceil(8 * f.vmax))
    } else {
        let c = f.comps[scan.comps[0].0];
        (c.bw, c.bh)
    };
    let total = mcux * mcuy;
    let mut bits = Bits::new(data, pos);
    let mut eobrun = 0u32;
    let mut rst_index = 0u8;
    for mcu in 0..total {
        if restart > 0 && mcu > 0 && mcu % restart == 0 {
            let at = bits.finish()?;
            // `finish` stopped at an FF; fill bytes may precede the code.
            let mut p = at;
            while data.get(p) == Some(&0xFF) {
                p += 1;
            }
            let code = data.get(p).copied().unwrap_or(0);
            if code != 0xD0 + rst_index {
                return Err(format!(
                    "expected restart marker RST{rst_index} at byte {at}, found FF {code:02X}"
                ));
            }
            rst_index = (rst_index + 1) % 8;
            bits = Bits::new(data, p + 1);
            eobrun = 0;
        }
        let (mx, my) = (mcu % mcux, mcu / mcux);
        for &(ci, d, a) in &tables {
            let c = f.comps[ci];
            let (bh, bv) = if interleaved { (c.h, c.v) } else { (1, 1) };
            for v in 0..bv {
                for h in 0..bh {
                    let (bx, by) = if interleaved {
                        (mx * c.h + h, my * c.v + v)
                    } else {
                        (mx, my)
                    };
                    let idx = (bx < c.bw && by < c.bh).then_some(by * c.bw + bx);
                    block(&mut bits, f, scan, d, a, &mut eobrun, nonzero, ci, idx)?;
                }
            }
        }
    }
    let mut at = bits.finish()?;
    // A restart marker directly after the last interval is tolerated.
    let mut p = at;
    while data.get(p) == Some(&0xFF) {
        p += 1;
    }
    if data.get(p).copied().is_some_and(is_rst) {
        at = p + 1;
    }
    Ok(at)
}

/// One block of a scan.
#[allow(clippy::too_many_arguments)]
fn block(
    bits: &mut Bits,
    f: &Frame,
    scan: &Scan,
    dc: Option<&Huffman>,
    ac: Option<&Huffman>,
    eobrun: &mut u32,
    nonzero: &mut [Vec<u64>],
    ci: usize,
    idx: Option<usize>,
) -> Result<(), String> {
    let bad = || "scan data codes a coefficient beyond the block".to_string();
    if !f.progressive {
        let (Some(dc), Some(ac)) = (dc, ac) else {
            return Err("scan lacks Huffman tables".into());
        };
        let t = bits.decode(dc)?;
        bits.bits(u32::from(t.min(16)))?;
        let mut k = 1;
        while k < 64 {
            let rs = bits.decode(ac)?;
            let (r, s) = (usize::from(rs >> 4), u32::from(rs & 15));
            if s == 0 {
                if r != 15 {
                    break;
                }
                k += 16;
                continue;
            }
            k += r;
            if k > 63 {
                return Err(bad());
            }
            bits.bits(s)?;
            k += 1;
        }
        return Ok(());
    }
    if scan.ss == 0 {
        if scan.ah == 0 {
            let dc = dc.ok_or("scan lacks a DC Huffman table")?;
            let t = bits.decode(dc)?;
            bits.bits(u32::from(t.min(16)))?;
        } else {
            bits.bits(1)?;
        }
        return Ok(());
    }
    let ac = ac.ok_or("scan lacks an AC Huffman table")?;
    let mut mask = idx.and_then(|i| nonzero[ci].get(i).copied()).unwrap_or(0);
    let (ss, se) = (scan.ss, scan.se);
    if scan.ah == 0 {
        if *eobrun > 0 {
            *eobrun -= 1;
            return Ok(());
        }
        let mut k = ss;
        while k <= se {
            let rs = bits.decode(ac)?;
            let (r, s) = (usize::from(rs >> 4), u32::from(rs & 15));
            if s == 0 {
                if r < 15 {
                    *eobrun = (1u32 << r) - 1 + bits.bits(r as u32)?;
                    break;
                }
                k += 16;
                continue;
            }
            k += r;
            if k > se {
                return Err(bad());
            }
            bits.bits(s)?;
            mask |= 1 << k;
            k += 1;
        }
    } else {
        let mut k = ss;
        if *eobrun == 0 {
            while k <= se {
                let rs = bits.decode(ac)?;
                let (mut r, s) = (i32::from(rs >> 4), rs & 15);
                if s != 0 {
                    if s != 1 {
                        return Err("bad refinement code in progressive scan".into());
                    }
                    bits.bits(1)?;
                } else if r != 15 {
                    *eobrun = (1u32 << r) + bits.bits(r as u32)?;
                    break;
                }
                loop {
                    if mask >> k & 1 == 1 {
                        bits.bits(1)?;
                    } else {
                        r -= 1;
                        if r < 0 {
                            break;
                        }
                    }
                    k += 1;
                    if k > se {
                        break;
                    }
                }
                if s != 0 {
                    if k > se {
                        return Err(bad());
                    }
                    mask |= 1 << k;
                }
                k += 1;
            }
        }
        if *eobrun > 0 {
            while k <= se {
                if mask >> k & 1 == 1 {
                    bits.bits(1)?;
                }
                k += 1;
            }
            *eobrun -= 1;
        }
    }
    if let Some(slot) = idx.and_then(|i| nonzero[ci].get_mut(i)) {
        *slot = mask;
    }
    Ok(())
}
