//! bf16 weight matrices packed once at load for the CPU's bf16 dot-product
//! instruction (AVX-512 BF16 `vdpbf16ps`: two bf16 products summed into each
//! f32 lane), and the matrix product that uses them.
//!
//! candle's CPU matmul has no bf16 kernel: it widens to f32, so `--dtype
//! bf16` on a CPU saved memory but no time. Here a layer's weight `(N, K)` is
//! rounded to bf16 and reordered into column panels of [`NR`] outputs whose
//! K pairs are adjacent (the order the instruction reads), the activations
//! are rounded to bf16 per call (their cost is `M·K` against the product's
//! `M·N·K`), and the products accumulate in f32. The packed copy replaces
//! the original tensor, so a 7B LLM needs 13.5 GB, not 13.5 + 27 GB.
//!
//! Which kernel runs is decided once per process ([`kernel`]): the AVX-512
//! BF16 tiles where the CPU has them, else none (the caller keeps candle's
//! path). `TRACKVLA_CPU_KERNELS=candle` forces that fallback on any machine.

use std::sync::OnceLock;

use half::bf16;
use rayon::prelude::*;

/// Output columns per packed panel: two 16-lane f32 vectors.
pub const NR: usize = 32;
/// Rows of the output computed per tile (24 accumulators of 32 registers).
const MR: usize = 12;
/// K pairs per cache block: a panel's block (256 × 128 B = 32 KiB) stays in
/// L1/L2 while every row tile of the activations passes over it.
const KC: usize = 256;

/// The bf16 matmul kernel this process uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// AVX-512 BF16 (`vdpbf16ps`): Intel Cooper Lake / Sapphire Rapids and
    /// later, AMD Zen 4 and later.
    Avx512Bf16,
}

impl Kernel {
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Avx512Bf16 => "avx512-bf16",
        }
    }
}

/// The environment switch that forces candle's path (for comparisons and
/// for testing the fallback on a machine that has the fast kernel).
pub const KERNELS_ENV: &str = "TRACKVLA_CPU_KERNELS";

/// The packed bf16 kernel of this CPU, unless [`KERNELS_ENV`] is `candle`;
/// `None` means bf16 on the CPU runs through candle (widened to f32).
pub fn kernel() -> Option<Kernel> {
    static K: OnceLock<Option<Kernel>> = OnceLock::new();
    *K.get_or_init(|| {
        if std::env::var(KERNELS_ENV).is_ok_and(|v| v.eq_ignore_ascii_case("candle")) {
            return None;
        }
        detect()
    })
}

/// The fast kernel the CPU supports, ignoring [`KERNELS_ENV`].
pub fn detect() -> Option<Kernel> {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bf16")
        {
            return Some(Kernel::Avx512Bf16);
        }
    }
    None
}

/// A weight matrix `(N, K)` in bf16, packed for [`Kernel`]: panel `p` holds
/// outputs `p·NR .. p·NR + NR`; within it, K pair `q` is `NR × 2` values
/// `W[p·NR + j, 2q + t]` at `j·2 + t`. N is padded to a multiple of [`NR`]
/// and K to a multiple of 2 with zeros.
pub struct PackedBf16 {
    data: Vec<bf16>,
    n: usize,
    k: usize,
    kpairs: usize,
}

impl std::fmt::Debug for PackedBf16 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "PackedBf16({}×{})", self.n, self.k)
    }
}

impl PackedBf16 {
    /// Packs `w` `(n, k)` row-major, given as any value convertible to bf16
    /// (f32 values are rounded to nearest even).
    pub fn pack<T: Copy + Sync>(
        w: &[T],
        n: usize,
        k: usize,
        to_bf16: impl Fn(T) -> bf16 + Sync,
    ) -> Self {
        assert_eq!(
            w.len(),
            n * k,
            "packed weight: {} values for {n}×{k}",
            w.len()
        );
        let kpairs = k.div_ceil(2);
        let panels = n.div_ceil(NR);
        let panel_len = kpairs * NR * 2;
        let mut data = vec![bf16::ZERO; panels * panel_len];
        data.par_chunks_mut(panel_len)
            .enumerate()
            .for_each(|(p, panel)| {
                for j in 0..NR {
                    let row = p * NR + j;
                    if row >= n {
                        break;
                    }
                    let src = &w[row * k..row * k + k];
                    for (kk, &v) in src.iter().enumerate() {
                        panel[(kk / 2) * NR * 2 + j * 2 + kk % 2] = to_bf16(v);
                    }
                }
            });
        Self { data, n, k, kpairs }
    }

    /// Output width N.
    pub fn n(&self) -> usize {
        self.n
    }
    /// Input width K.
    pub fn k(&self) -> usize {
        self.k
    }

    /// The weight `(n, k)` row-major as f32 (exact: every bf16 is an f32).
    pub fn unpack(&self) -> Vec<f32> {
        let mut w = vec![0f32; self.n * self.k];
        let panel_len = self.kpairs * NR * 2;
        for (row, out) in w.chunks_mut(self.k.max(1)).enumerate().take(self.n) {
            let (p, j) = (row / NR, row % NR);
            let panel = &self.data[p * panel_len..(p + 1) * panel_len];
            for (kk, o) in out.iter_mut().enumerate() {
                *o = panel[(kk / 2) * NR * 2 + j * 2 + kk % 2].to_f32();
            }
        }
        w
    }

    /// `a Wᵀ (+ bias)`: `a` is `(m, k)` row-major f32, the result `(m, n)`.
    /// The activations are rounded to bf16; products accumulate in f32.
    pub fn matmul(&self, kernel: Kernel, a: &[f32], m: usize, bias: Option<&[f32]>) -> Vec<f32> {
        assert_eq!(
            a.len(),
            m * self.k,
            "packed matmul: {} values for {m}×{}",
            a.len(),
            self.k
        );
        if let Some(b) = bias {
            assert_eq!(
                b.len(),
                self.n,
                "packed matmul: bias of {} for {} outputs",
                b.len(),
                self.n
            );
        }
        let mut c = vec![0f32; m * self.n];
        if m == 0 || self.n == 0 {
            return c;
        }
        match kernel {
            Kernel::Avx512Bf16 => {
                #[cfg(target_arch = "x86_64")]
                {
                    // SAFETY: `Kernel::Avx512Bf16` is only produced by `detect`
                    // after checking the CPU has avx512f and avx512bf16.
                    unsafe { avx512::matmul(self, a, m, bias, &mut c) }
                }
                #[cfg(not(target_arch = "x86_64"))]
                {
                    unreachable!("no AVX-512 kernel off x86-64")
                }
            }
        }
        c
    }
}

/// An elementwise function applied to a product's output in the same call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    /// Exact (erf) GELU, `x/2 · (1 + erf(x/√2))`: EVA's MLP and the projector.
    GeluErf,
}

/// erf for f32 (a rational approximation, |error| < 5e-7 against f64's erf;
/// exact ±1 past ±4): a form the compiler vectorizes, unlike a libm call.
#[inline(always)]
fn erf(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let p = -2.726_142e-10_f32;
    let p = p * x2 + 2.770_681_4e-8;
    let p = p * x2 - 2.101_024e-6;
    let p = p * x2 - 5.692_506_4e-5;
    let p = p * x2 - 7.349_906_3e-4;
    let p = p * x2 - 2.954_600_1e-3;
    let p = p * x2 - 1.609_603_3e-2;
    let q = -1.456_607_2e-5f32;
    let q = q * x2 - 2.133_740_6e-4;
    let q = q * x2 - 1.682_827e-3;
    let q = q * x2 - 7.373_329_2e-3;
    let q = q * x2 - 1.426_474e-2;
    x * p / q
}

#[inline(always)]
fn gelu_erf_slice(c: &mut [f32]) {
    for x in c.iter_mut() {
        *x = 0.5 * *x * (1.0 + erf(*x * std::f32::consts::FRAC_1_SQRT_2));
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gelu_erf_slice_avx512(c: &mut [f32]) {
    gelu_erf_slice(c)
}

/// GELU over a chunk, 16 lanes wide where the CPU has AVX-512.
fn gelu_erf_chunk(c: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has avx512f (checked just above).
        return unsafe { gelu_erf_slice_avx512(c) };
    }
    gelu_erf_slice(c)
}

/// Applies `act` to every element of `v`, in parallel chunks.
pub fn apply_activation(v: &mut [f32], act: Activation) {
    match act {
        Activation::GeluErf => v.par_chunks_mut(1 << 14).for_each(gelu_erf_chunk),
    }
}

/// A raw output pointer shared by the tasks that write disjoint column panels.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: each task writes only the columns of its own panels.
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

impl OutPtr {
    /// The element at `i` (a method, so closures capture the whole wrapper).
    fn at(self, i: usize) -> *mut f32 {
        self.0.wrapping_add(i)
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use half::bf16;
    use rayon::prelude::*;

    use super::{OutPtr, PackedBf16, KC, MR, NR};

    /// Rounds `src` f32 to bf16 (nearest even) into `dst` (≥ `src.len()`;
    /// the rest is left as it is).
    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn to_bf16_row(src: &[f32], dst: &mut [bf16]) {
        let chunks = src.len() / 32;
        for i in 0..chunks {
            let lo = _mm512_loadu_ps(src.as_ptr().add(i * 32));
            let hi = _mm512_loadu_ps(src.as_ptr().add(i * 32 + 16));
            let v = _mm512_cvtne2ps_pbh(hi, lo);
            _mm512_storeu_si512(
                dst.as_mut_ptr().add(i * 32) as *mut _,
                std::mem::transmute::<__m512bh, __m512i>(v),
            );
        }
        for i in chunks * 32..src.len() {
            dst[i] = bf16::from_f32(src[i]);
        }
    }

    /// The operands of one tile (see [`tile`]).
    #[derive(Clone, Copy)]
    struct Tile {
        a: *const bf16,
        lda: usize,
        b: *const bf16,
        kpairs: usize,
        c: *mut f32,
        ldc: usize,
        mask: u32,
        accumulate: bool,
        bias: *const f32,
    }

    /// One tile: `R` rows × [`NR`] columns over `kpairs` K pairs. `a` points at
    /// the tile's first row (stride `lda` bf16), `b` at the panel's block,
    /// `c` at the output tile (stride `ldc`). Lanes outside `mask` are neither
    /// read nor written. The first K block starts from the bias (or zero),
    /// later ones from `c`.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn tile<const R: usize>(t: Tile) {
        let Tile {
            a,
            lda,
            b,
            kpairs,
            c,
            ldc,
            mask,
            accumulate,
            bias,
        } = t;
        let mut acc0 = [_mm512_setzero_ps(); R];
        let mut acc1 = [_mm512_setzero_ps(); R];
        for q in 0..kpairs {
            let bq = b.add(q * NR * 2);
            let b0: __m512bh = std::mem::transmute(_mm512_loadu_si512(bq as *const _));
            let b1: __m512bh = std::mem::transmute(_mm512_loadu_si512(bq.add(32) as *const _));
            for r in 0..R {
                let pair = (a.add(r * lda + 2 * q) as *const i32).read_unaligned();
                let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(pair));
                acc0[r] = _mm512_dpbf16_ps(acc0[r], av, b0);
                acc1[r] = _mm512_dpbf16_ps(acc1[r], av, b1);
            }
        }
        let m0 = (mask & 0xffff) as u16;
        let m1 = (mask >> 16) as u16;
        for r in 0..R {
            let cr = c.add(r * ldc);
            let (mut x0, mut x1) = (acc0[r], acc1[r]);
            if accumulate {
                x0 = _mm512_add_ps(x0, _mm512_maskz_loadu_ps(m0, cr));
                x1 = _mm512_add_ps(x1, _mm512_maskz_loadu_ps(m1, cr.add(16)));
            } else if !bias.is_null() {
                x0 = _mm512_add_ps(x0, _mm512_maskz_loadu_ps(m0, bias));
                x1 = _mm512_add_ps(x1, _mm512_maskz_loadu_ps(m1, bias.add(16)));
            }
            _mm512_mask_storeu_ps(cr, m0, x0);
            _mm512_mask_storeu_ps(cr.add(16), m1, x1);
        }
    }

    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn tile_dyn(rows: usize, t: Tile) {
        macro_rules! go {
            ($r:literal) => {
                tile::<$r>(t)
            };
        }
        match rows {
            1 => go!(1),
            2 => go!(2),
            3 => go!(3),
            4 => go!(4),
            5 => go!(5),
            6 => go!(6),
            7 => go!(7),
            8 => go!(8),
            9 => go!(9),
            10 => go!(10),
            11 => go!(11),
            _ => go!(12),
        }
    }

    /// See [`PackedBf16::matmul`]. Tasks own column panels; inside one, K
    /// blocks outside, row tiles inside.
    ///
    /// # Safety
    /// The CPU must have avx512f and avx512bf16.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(super) unsafe fn matmul(
        w: &PackedBf16,
        a: &[f32],
        m: usize,
        bias: Option<&[f32]>,
        c: &mut [f32],
    ) {
        let (n, k, kpairs) = (w.n, w.k, w.kpairs);
        // Rows of the rounded activations a whole number of cache lines
        // apart, and an odd number of them: with a power-of-two stride
        // (K = 4096: 8 KiB) the 12 rows of a tile would share one L1 set
        // (measured: 13–15 % of a K = 4096 product).
        let lda = 32 * ((kpairs * 2).div_ceil(32) | 1);
        let mut ab = vec![bf16::ZERO; m * lda];
        let rows_per_task = (1usize << 16).div_ceil(k.max(1)).max(1);
        ab.par_chunks_mut(lda * rows_per_task)
            .zip(a.par_chunks(k * rows_per_task))
            .for_each(|(dst, src)| {
                for (d, s) in dst.chunks_mut(lda).zip(src.chunks(k)) {
                    // SAFETY: same CPU features as the caller.
                    unsafe { to_bf16_row(s, d) }
                }
            });
        let panels = n.div_ceil(NR);
        let panel_len = kpairs * NR * 2;
        let out = OutPtr(c.as_mut_ptr());
        let bias_ptr = bias.map(|b| b.as_ptr() as usize);
        let ab = &ab;
        // Enough tasks to balance the threads, few enough that each streams
        // a long run of its panel.
        let threads = rayon::current_num_threads().max(1);
        let per_task = panels.div_ceil(threads * 4).max(1);
        (0..panels.div_ceil(per_task))
            .into_par_iter()
            .for_each(|t| {
                let task = t * per_task..((t + 1) * per_task).min(panels);
                // K blocks outermost: one block of the activations (rows × KC
                // pairs) stays in L2 while it meets every panel of the task.
                let mut q0 = 0;
                while q0 < kpairs {
                    let qn = (kpairs - q0).min(KC);
                    for p in task.clone() {
                        let col = p * NR;
                        let width = (n - col).min(NR);
                        let mask: u32 = if width == NR {
                            u32::MAX
                        } else {
                            (1u32 << width) - 1
                        };
                        let bias = bias_ptr
                            .map_or(std::ptr::null(), |b| (b as *const f32).wrapping_add(col));
                        let block = w.data.as_ptr().wrapping_add(p * panel_len + q0 * NR * 2);
                        let mut r0 = 0;
                        while r0 < m {
                            let rows = (m - r0).min(MR);
                            // SAFETY: the tile lies inside `ab` (rows r0.., pairs
                            // q0..q0+qn), the panel, and `c` (masked columns).
                            unsafe {
                                tile_dyn(
                                    rows,
                                    Tile {
                                        a: ab.as_ptr().add(r0 * lda + 2 * q0),
                                        lda,
                                        b: block,
                                        kpairs: qn,
                                        c: out.at(r0 * n + col),
                                        ldc: n,
                                        mask,
                                        accumulate: q0 > 0,
                                        bias,
                                    },
                                )
                            };
                            r0 += rows;
                        }
                    }
                    q0 += qn;
                }
            });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn rounded(v: &[f32]) -> Vec<f64> {
        v.iter()
            .map(|&x| bf16::from_f32(x).to_f32() as f64)
            .collect()
    }

    /// The packed product against an f64 product of the same bf16-rounded
    /// operands: the only error left is f32 accumulation, bounded by
    /// `K·2⁻²³·Σ|a||w|`-ish; the test allows 1e-5 relative to `Σ|a||w|`.
    fn check(m: usize, n: usize, k: usize, with_bias: bool) {
        let Some(kernel) = detect() else {
            eprintln!("no bf16 kernel on this CPU: packing and unpacking only");
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
            let w: Vec<f32> = (0..n * k).map(|_| rng.random_range(-1.0..1.0)).collect();
            let p = PackedBf16::pack(&w, n, k, bf16::from_f32);
            let back = p.unpack();
            for (x, y) in w.iter().zip(&back) {
                assert_eq!(bf16::from_f32(*x).to_f32(), *y);
            }
            return;
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64((m * 31 + n * 7 + k) as u64);
        let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-2.0..2.0)).collect();
        let w: Vec<f32> = (0..n * k).map(|_| rng.random_range(-1.0..1.0)).collect();
        let bias: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let p = PackedBf16::pack(&w, n, k, bf16::from_f32);
        assert_eq!(
            p.unpack(),
            rounded(&w).iter().map(|&x| x as f32).collect::<Vec<_>>()
        );
        let c = p.matmul(kernel, &a, m, with_bias.then_some(&bias[..]));
        let (ar, wr) = (rounded(&a), rounded(&w));
        for i in 0..m {
            for j in 0..n {
                let mut s = if with_bias { bias[j] as f64 } else { 0.0 };
                let mut mag = s.abs();
                for kk in 0..k {
                    s += ar[i * k + kk] * wr[j * k + kk];
                    mag += (ar[i * k + kk] * wr[j * k + kk]).abs();
                }
                let got = c[i * n + j] as f64;
                assert!(
                    (got - s).abs() <= 1e-5 * mag.max(1.0),
                    "{m}×{n}×{k} [{i},{j}]: {got} vs {s} (Σ|·| {mag})"
                );
            }
        }
    }

    #[test]
    fn gelu_erf_matches_candles_exact_gelu() {
        // Every 1/1000 over [-10, 10], plus the extremes.
        let mut x: Vec<f32> = (-10_000..=10_000).map(|i| i as f32 * 1e-3).collect();
        x.extend([-1e4f32, 1e4, -40.0, 40.0, 1e-30, -1e-30]);
        let want = candle_core::Tensor::new(x.as_slice(), &candle_core::Device::Cpu)
            .and_then(|t| t.gelu_erf())
            .and_then(|t| t.to_vec1::<f32>())
            .expect("candle's gelu_erf");
        let mut got = x.clone();
        apply_activation(&mut got, Activation::GeluErf);
        let worst = x
            .iter()
            .zip(got.iter().zip(&want))
            .map(|(&x, (&g, &w))| (g - w).abs() / x.abs().max(1.0))
            .fold(0f32, f32::max);
        eprintln!("gelu: worst difference {worst:e} (relative to max(1, |x|))");
        assert!(
            worst <= 1e-6,
            "gelu differs by {worst:e} (relative to max(1, |x|))"
        );
    }

    #[test]
    fn matches_an_f64_product_of_the_rounded_operands() {
        // Tile edges in every direction: rows not a multiple of 12, outputs
        // not a multiple of 32, odd K, K past one cache block (512).
        for &(m, n, k) in &[
            (1, 1, 1),
            (1, 32, 2),
            (5, 33, 7),
            (12, 64, 64),
            (13, 40, 513),
            (25, 96, 1030),
            (40, 30, 96),
            (3, 200, 1536),
        ] {
            check(m, n, k, false);
            check(m, n, k, true);
        }
    }
}
