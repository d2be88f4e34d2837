//! Fast random streams for the twin camera's sensor noise, written so that a loop over them
//! vectorises: four independent xoshiro256++ generators side by side ([`LaneRng`], one per
//! 64-bit lane) and standard normal deviates by the ziggurat method
//! ([`LaneRng::fill_normal`]).
//!
//! **Ziggurat** (Marsaglia & Tsang 2000). The normal density `f(x) = exp(−x²/2)` (unnormalised)
//! is covered by [`ZIG_LAYERS`] horizontal layers of equal area V: layer i ≥ 1 is the
//! rectangle `[0, x_i] × [f(x_i), f(x_{i+1})]`, and layer 0 is the strip under `f(R)`, R = x_1,
//! with the tail beyond R folded in as a strip of width `x_0 = V/f(R)`. One 64-bit draw picks
//! a layer (its low bits) and a signed u ∈ (−½, ½) (its top 52 bits) for `x = 2u·x_i`. When
//! `|x| < x_{i+1}` the point lies under f whatever its height, and x is the deviate. That is
//! 99.57% of draws at 1024 layers, so the vector loop needs no transcendental function. The other
//! draws finish one at a time, in order after the vector pass, with further draws of the same
//! generators: layer 0 samples the tail by Marsaglia's method (1964), and a wedge of layer i
//! accepts x when a uniform height in the layer lies under f(x), else the draw starts again.
//! This is exact: every accepted x has density f.
//! u takes the 2⁵² values `(k + ½)·2⁻⁵² − ½`, symmetric about 0 and never 0. The tables are computed
//! once, with the crate `libm`'s pure-Rust `exp`, `log` and `erfc`, so they are the same on
//! every platform.

use rand::RngCore;

/// Generators side by side.
pub const LANES: usize = 4;

/// Four xoshiro256++ generators (Blackman & Vigna 2018), their states interleaved so that one
/// step of all four is a handful of vector instructions. Seeded from another generator, so a
/// frame's draws are a function of the seed of the run.
#[derive(Debug, Clone)]
pub struct LaneRng {
    s: [[u64; LANES]; 4],
    /// [`LaneRng::fill_normal`]'s draws outside their layer's core: (index, draw). Empty
    /// between calls ([`LaneRng::finish_normal`] empties it).
    pending: Vec<(usize, u64)>,
}

impl LaneRng {
    /// Four generators whose states are sixteen draws of `rng` (an all-zero state, which
    /// xoshiro cannot leave, is replaced by a fixed non-zero one).
    pub fn from_rng(rng: &mut impl RngCore) -> Self {
        let mut s = [[0u64; LANES]; 4];
        for word in &mut s {
            for v in word.iter_mut() {
                *v = rng.next_u64();
            }
        }
        let zero: Vec<bool> = (0..LANES).map(|l| s.iter().all(|w| w[l] == 0)).collect();
        for (v, zero) in s[0].iter_mut().zip(zero) {
            if zero {
                *v = 0x9E37_79B9_7F4A_7C15;
            }
        }
        Self {
            s,
            pending: Vec::new(),
        }
    }

    /// One step of each generator: four independent 64-bit draws.
    #[inline(always)]
    pub fn step(&mut self) -> [u64; LANES] {
        let [s0, s1, s2, s3] = &mut self.s;
        let mut out = [0u64; LANES];
        for l in 0..LANES {
            out[l] = s0[l]
                .wrapping_add(s3[l])
                .rotate_left(23)
                .wrapping_add(s0[l]);
            let t = s1[l] << 17;
            s2[l] ^= s0[l];
            s3[l] ^= s1[l];
            s1[l] ^= s2[l];
            s0[l] ^= s3[l];
            s2[l] ^= t;
            s3[l] = s3[l].rotate_left(45);
        }
        out
    }

    /// Fill `out` with independent standard normal deviates: one step of the generators
    /// per four (an odd remainder draws a whole step and keeps part of it), then the draws
    /// outside their layer's core finished in order (see the module doc).
    #[inline(always)]
    pub fn fill_normal(&mut self, out: &mut [f64]) {
        #[cfg(target_arch = "x86_64")]
        if avx2::fill_normal(self, out) {
            self.finish_normal(out);
            return;
        }
        self.fill_normal_scalar(out);
    }

    /// [`Self::fill_normal`] one lane at a time (the reference of the AVX2 copy).
    #[inline(always)]
    pub fn fill_normal_scalar(&mut self, out: &mut [f64]) {
        let z = ziggurat();
        for (b, block) in out.chunks_mut(LANES).enumerate() {
            let draws = self.step();
            for (l, (o, &d)) in block.iter_mut().zip(&draws).enumerate() {
                let (x, core) = z.core(d);
                *o = x;
                if !core {
                    self.pending.push((LANES * b + l, d));
                }
            }
        }
        self.finish_normal(out);
    }

    /// The pending draws of [`Self::fill_normal`], finished in order with further steps of
    /// the generators (their four draws taken one at a time; what is left is dropped).
    fn finish_normal(&mut self, out: &mut [f64]) {
        if self.pending.is_empty() {
            return;
        }
        let pending = std::mem::take(&mut self.pending);
        let z = ziggurat();
        let (mut buf, mut k) = ([0u64; LANES], LANES);
        let mut next = || {
            if k == LANES {
                buf = self.step();
                k = 0;
            }
            k += 1;
            buf[k - 1]
        };
        for &(j, d) in &pending {
            out[j] = z.finish(d, &mut next);
        }
        self.pending = pending;
        self.pending.clear();
    }
}

/// Layers of [`LaneRng::fill_normal`]'s ziggurat (a power of two: the draw's low bits).
pub const ZIG_LAYERS: usize = 1024;

/// The ziggurat's tables (see the module doc); x decreases from `x_0 = V/f(R)` and `x_1 = R`
/// to `x_N = 0`.
#[derive(Debug)]
struct Ziggurat {
    /// Per layer i: `(2 x_i, x_{i+1} / (2 x_i))`, the scale of u and the bound on |u| of the
    /// layer's core, side by side for one load.
    core: Vec<[f64; 2]>,
    /// `x_i`, i = 0..=N.
    x: Vec<f64>,
    /// `f(x_i)`.
    f: Vec<f64>,
}

fn ziggurat() -> &'static Ziggurat {
    static Z: std::sync::OnceLock<Ziggurat> = std::sync::OnceLock::new();
    Z.get_or_init(|| Ziggurat::with_layers(ZIG_LAYERS))
}

/// The layer a draw picks: its low bits.
#[inline(always)]
fn layer(d: u64) -> usize {
    (d & (ZIG_LAYERS as u64 - 1)) as usize
}

/// The density without its normalisation.
fn density(x: f64) -> f64 {
    libm::exp(-0.5 * x * x)
}

/// The signed uniform `(k + ½)·2⁻⁵² − ½` from a draw's top 52 bits: in (−½, ½), symmetric
/// about 0 and never 0 (both steps exact).
#[inline(always)]
fn signed_half(bits: u64) -> f64 {
    (one_to_two(bits) - 1.5) + f64::EPSILON / 2.0
}

impl Ziggurat {
    /// The tables for `n` layers, R by bisection so that they close at the top: with
    /// `V(R) = R f(R) + ∫_R^∞ f`, `x_{i+1} = f⁻¹(f(x_i) + V/x_i)` from `x_1 = R` must reach
    /// `f(x_{N−1}) + V/x_{N−1} = 1`.
    fn with_layers(n: usize) -> Self {
        // The layers from R, or None when they reach the top before N (R too small).
        let layers = |r: f64| -> Option<(Vec<f64>, f64)> {
            let v = r * density(r)
                + (std::f64::consts::PI / 2.0).sqrt() * libm::erfc(r / std::f64::consts::SQRT_2);
            let mut x = vec![0.0; n + 1];
            x[0] = v / density(r);
            x[1] = r;
            for i in 1..n - 1 {
                let y = density(x[i]) + v / x[i];
                if y >= 1.0 {
                    return None;
                }
                x[i + 1] = (-2.0 * libm::log(y)).sqrt();
            }
            let top = density(x[n - 1]) + v / x[n - 1] - 1.0;
            Some((x, top))
        };
        let (mut lo, mut hi) = (1.0_f64, 8.0_f64);
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if mid <= lo || mid >= hi {
                break;
            }
            match layers(mid) {
                Some((_, top)) if top < 0.0 => hi = mid,
                _ => lo = mid,
            }
        }
        let (x, _) = layers(hi).expect("the bisection's upper end closes");
        let f: Vec<f64> = x.iter().map(|&x| density(x)).collect();
        let core = (0..n)
            .map(|i| [2.0 * x[i], x[i + 1] / (2.0 * x[i])])
            .collect();
        Self { core, x, f }
    }

    /// The deviate of draw `d` in its layer, and whether it lies in the layer's core (then it
    /// is final).
    #[inline(always)]
    fn core(&self, d: u64) -> (f64, bool) {
        let [w, lim] = self.core[layer(d)];
        let u = signed_half(d);
        (u * w, u.abs() < lim)
    }

    /// The deviate of a draw outside its layer's core: the tail (layer 0) or the wedge test,
    /// and new draws from `next` until one is accepted.
    fn finish(&self, mut d: u64, next: &mut impl FnMut() -> u64) -> f64 {
        loop {
            let (x, core) = self.core(d);
            if core {
                return x;
            }
            let i = layer(d);
            if i == 0 {
                // Marsaglia's tail: x = −ln(u₁)/R, y = −ln(u₂) until 2y > x², then R + x.
                let r = self.x[1];
                loop {
                    let t = -libm::log(2.0 - one_to_two(next())) / r;
                    let y = -libm::log(2.0 - one_to_two(next()));
                    if 2.0 * y > t * t {
                        return (r + t).copysign(x);
                    }
                }
            }
            let height = self.f[i] + (one_to_two(next()) - 1.0) * (self.f[i + 1] - self.f[i]);
            if height < density(x) {
                return x;
            }
            d = next();
        }
    }
}

/// Bits of a 16-bit field that index a guide table ([`LaneRng::fill_guided`]).
pub const GUIDE_BITS: u32 = 14;

/// Pixels [`LaneRng::fill_guided`] draws from one step of the four generators: four 16-bit
/// fields of each lane's draw.
pub const GUIDED_PER_STEP: usize = 4 * LANES;

/// The mark of a guide entry [`LaneRng::fill_guided`] cannot resolve by itself.
pub const GUIDE_MARK: u16 = u16::MAX;

/// A block of [`GUIDED_PER_STEP`] pixels of [`LaneRng::fill_guided`] that read a
/// [`GUIDE_MARK`]: the block's index, the draws its fields came from, and which of its
/// pixels read one (bit `p` for pixel `p`).
pub type MarkedBlock = (usize, [u64; LANES], u16);

/// The guide index of pixel `p` (< [`GUIDED_PER_STEP`]) of a block drawn as `draws`: the low
/// [`GUIDE_BITS`] of the 16-bit field `p` of the draws in memory order (lane `p / 4`, bits
/// `16 (p mod 4)` on).
#[inline(always)]
pub fn guided_index(draws: &[u64; LANES], p: usize) -> usize {
    ((draws[p / 4] >> (16 * (p % 4))) & ((1 << GUIDE_BITS) - 1)) as usize
}

impl LaneRng {
    /// Fill `out` (its length a multiple of [`GUIDED_PER_STEP`]) by a guide table: pixel
    /// `p` of each block of [`GUIDED_PER_STEP`] is `offset + guide[guided_index(draws, p)]`
    /// (wrapping), `draws` one step of the generators. A block with an entry equal to
    /// [`GUIDE_MARK`] is noted in `marked`, so that the caller can draw those pixels itself.
    /// `guide` has at least 2^[`GUIDE_BITS`] entries. Where the CPU has AVX2 the generators
    /// and the marks run in vectors (the table reads stay scalar: AVX2's gathers cost more,
    /// 30 cycles for eight on Zen 3); the pixels and marks are the same either way (tested).
    pub fn fill_guided(
        &mut self,
        guide: &[u16],
        offset: u16,
        out: &mut [u16],
        marked: &mut Vec<MarkedBlock>,
    ) {
        assert!(guide.len() >= 1 << GUIDE_BITS, "guide table too short");
        assert!(
            out.len().is_multiple_of(GUIDED_PER_STEP),
            "not whole blocks"
        );
        #[cfg(target_arch = "x86_64")]
        if avx2::fill_guided(self, guide, offset, out, marked) {
            return;
        }
        self.fill_guided_scalar(guide, offset, out, marked);
    }

    /// [`Self::fill_guided`] one pixel at a time (the reference of the AVX2 copy).
    pub fn fill_guided_scalar(
        &mut self,
        guide: &[u16],
        offset: u16,
        out: &mut [u16],
        marked: &mut Vec<MarkedBlock>,
    ) {
        for (n, block) in out.chunks_exact_mut(GUIDED_PER_STEP).enumerate() {
            let draws = self.step();
            let mut mark = 0u16;
            for (p, px) in block.iter_mut().enumerate() {
                let g = guide[guided_index(&draws, p)];
                *px = offset.wrapping_add(g);
                mark |= u16::from(g == GUIDE_MARK) << p;
            }
            if mark != 0 {
                marked.push((n, draws, mark));
            }
        }
    }
}

const ONE_BITS: u64 = 0x3FF0_0000_0000_0000;

/// The value in [1, 2) whose mantissa is the top 52 bits of `bits`.
#[inline(always)]
fn one_to_two(bits: u64) -> f64 {
    f64::from_bits((bits >> 12) | ONE_BITS)
}

/// Whether this CPU has AVX2 and FMA, which the crate's vector copies are compiled for.
#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx2_fma() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

/// [`LaneRng::fill_normal`] and [`LaneRng::fill_guided`] in AVX2 intrinsics: the same draws and
/// the same operations in the same order, so the same bits as their scalar references (tested),
/// four lanes at a time.
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{
        has_avx2_fma, layer, ziggurat, LaneRng, MarkedBlock, GUIDED_PER_STEP, GUIDE_BITS,
        GUIDE_MARK, LANES, ONE_BITS, ZIG_LAYERS,
    };

    /// The deviates, or false (nothing drawn) when this CPU lacks AVX2 or FMA.
    pub(super) fn fill_normal(lanes: &mut LaneRng, out: &mut [f64]) -> bool {
        if !has_avx2_fma() {
            return false;
        }
        // SAFETY: the CPU has AVX2 and FMA (checked above); every load and store below goes
        // through a bounds-checked array or slice reference.
        unsafe { fill_normal_avx2(lanes, out) };
        true
    }

    macro_rules! rotl {
        ($x:expr, $k:literal) => {
            _mm256_or_si256(
                _mm256_slli_epi64::<$k>($x),
                _mm256_srli_epi64::<{ 64 - $k }>($x),
            )
        };
    }

    #[target_feature(enable = "avx2,fma")]
    fn load(a: &[u64; LANES]) -> __m256i {
        // SAFETY: `a` is 32 readable bytes; the load is unaligned.
        unsafe { _mm256_loadu_si256(a.as_ptr().cast()) }
    }

    #[target_feature(enable = "avx2,fma")]
    fn store(a: &mut [u64; LANES], v: __m256i) {
        // SAFETY: `a` is 32 writable bytes; the store is unaligned.
        unsafe { _mm256_storeu_si256(a.as_mut_ptr().cast(), v) }
    }

    #[target_feature(enable = "avx2,fma")]
    fn store_pd(a: &mut [f64], v: __m256d) {
        let a: &mut [f64; 4] = (&mut a[..4]).try_into().expect("four lanes");
        // SAFETY: `a` is 32 writable bytes; the store is unaligned.
        unsafe { _mm256_storeu_pd(a.as_mut_ptr(), v) }
    }

    /// One step of the four generators: `LaneRng::step`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn next(s: &mut [__m256i; 4]) -> __m256i {
        let [s0, s1, s2, s3] = s;
        let out = _mm256_add_epi64(rotl!(_mm256_add_epi64(*s0, *s3), 23), *s0);
        let t = _mm256_slli_epi64::<17>(*s1);
        *s2 = _mm256_xor_si256(*s2, *s0);
        *s3 = _mm256_xor_si256(*s3, *s1);
        *s1 = _mm256_xor_si256(*s1, *s2);
        *s0 = _mm256_xor_si256(*s0, *s3);
        *s2 = _mm256_xor_si256(*s2, t);
        *s3 = rotl!(*s3, 45);
        out
    }

    /// `LaneRng::fill_guided`, or false (nothing drawn) when this CPU lacks AVX2.
    pub(super) fn fill_guided(
        lanes: &mut LaneRng,
        guide: &[u16],
        offset: u16,
        out: &mut [u16],
        marked: &mut Vec<MarkedBlock>,
    ) -> bool {
        if !has_avx2_fma() {
            return false;
        }
        // SAFETY: the CPU has AVX2 and FMA (checked above); every load and store goes through
        // a bounds-checked reference.
        unsafe { fill_guided_avx2(lanes, guide, offset, out, marked) };
        true
    }

    #[target_feature(enable = "avx2,fma")]
    fn fill_guided_avx2(
        lanes: &mut LaneRng,
        guide: &[u16],
        offset: u16,
        out: &mut [u16],
        marked: &mut Vec<MarkedBlock>,
    ) {
        let guide: &[u16; 1 << GUIDE_BITS] = guide[..1 << GUIDE_BITS]
            .try_into()
            .expect("guide table too short");
        let mut s = [
            load(&lanes.s[0]),
            load(&lanes.s[1]),
            load(&lanes.s[2]),
            load(&lanes.s[3]),
        ];
        let index_mask = _mm256_set1_epi16(((1 << GUIDE_BITS) - 1) as i16);
        let offset = _mm256_set1_epi16(offset as i16);
        let mark = _mm256_set1_epi16(GUIDE_MARK as i16);
        // In batches: the generators' steps and the indices in vectors, then the table
        // reads one pixel at a time, then the marks and the offset in vectors.
        const BATCH: usize = 64;
        let mut draws = [[0u64; LANES]; BATCH];
        let mut idx = [[0u16; GUIDED_PER_STEP]; BATCH];
        for (c, batch) in out.chunks_mut(BATCH * GUIDED_PER_STEP).enumerate() {
            let blocks = batch.len() / GUIDED_PER_STEP;
            for (d, i) in draws.iter_mut().zip(idx.iter_mut()).take(blocks) {
                let v = next(&mut s);
                store(d, v);
                // SAFETY: `i` is 32 writable bytes; the store is unaligned.
                unsafe {
                    _mm256_storeu_si256(i.as_mut_ptr().cast(), _mm256_and_si256(v, index_mask))
                };
            }
            for (block, i) in batch.chunks_exact_mut(GUIDED_PER_STEP).zip(&idx) {
                for (p, &j) in block.iter_mut().zip(i) {
                    // Masked already; the mask again lets the compiler drop the bounds check.
                    *p = guide[usize::from(j) & ((1 << GUIDE_BITS) - 1)];
                }
            }
            for (b, block) in batch.chunks_exact_mut(GUIDED_PER_STEP).enumerate() {
                let block: &mut [u16; GUIDED_PER_STEP] = block.try_into().expect("one block");
                // SAFETY: `block` is 32 readable and writable bytes; unaligned.
                let g = unsafe { _mm256_loadu_si256(block.as_ptr().cast()) };
                let bytes = _mm256_movemask_epi8(_mm256_cmpeq_epi16(g, mark)) as u32;
                if bytes != 0 {
                    // Two mask bits per pixel: keep the even ones.
                    let pixels = (0..GUIDED_PER_STEP)
                        .fold(0u16, |m, p| m | (u16::from(bytes >> (2 * p) & 1 == 1) << p));
                    marked.push((c * BATCH + b, draws[b], pixels));
                }
                // SAFETY: as above.
                unsafe {
                    _mm256_storeu_si256(block.as_mut_ptr().cast(), _mm256_add_epi16(g, offset))
                };
            }
        }
        for (w, v) in s.into_iter().enumerate() {
            store(&mut lanes.s[w], v);
        }
    }

    #[target_feature(enable = "avx2,fma")]
    fn fill_normal_avx2(lanes: &mut LaneRng, out: &mut [f64]) {
        let z = ziggurat();
        let table: &[[f64; 2]; ZIG_LAYERS] = z.core[..].try_into().expect("one entry a layer");
        let mut s = [
            load(&lanes.s[0]),
            load(&lanes.s[1]),
            load(&lanes.s[2]),
            load(&lanes.s[3]),
        ];
        let one = _mm256_set1_epi64x(ONE_BITS as i64);
        let (c15, half_ulp) = (_mm256_set1_pd(1.5), _mm256_set1_pd(f64::EPSILON / 2.0));
        let sign = _mm256_set1_pd(-0.0);
        let mut d = [0u64; LANES];
        // One block: the draws' deviates and the mask of those in their layer's core
        // (`Ziggurat::core`: the same operations, so the same bits).
        let block = |s: &mut [__m256i; 4], d: &mut [u64; LANES]| {
            let v = next(s);
            store(d, v);
            let entry = |l: usize| {
                let e = &table[layer(d[l])];
                // SAFETY: `e` is 16 readable bytes; the load is unaligned.
                unsafe { _mm_loadu_pd(e.as_ptr()) }
            };
            // Lanes 0 and 2, and 1 and 3, in the two halves; then (w₀ w₁ w₂ w₃), (lim …).
            let a = _mm256_insertf128_pd::<1>(_mm256_castpd128_pd256(entry(0)), entry(2));
            let b = _mm256_insertf128_pd::<1>(_mm256_castpd128_pd256(entry(1)), entry(3));
            let (w, lim) = (_mm256_unpacklo_pd(a, b), _mm256_unpackhi_pd(a, b));
            let u = _mm256_add_pd(
                _mm256_sub_pd(
                    _mm256_castsi256_pd(_mm256_or_si256(_mm256_srli_epi64::<12>(v), one)),
                    c15,
                ),
                half_ulp,
            );
            let core = _mm256_cmp_pd::<_CMP_LT_OQ>(_mm256_andnot_pd(sign, u), lim);
            (_mm256_mul_pd(u, w), _mm256_movemask_pd(core))
        };
        // Whole blocks, then a short last one that keeps part of its block (as
        // `LaneRng::fill_normal_scalar`); the separate loop keeps the whole blocks' stores
        // unconditional.
        let whole = out.len() - out.len() % LANES;
        let mut blocks = out.chunks_exact_mut(LANES);
        for (b, ch) in (&mut blocks).enumerate() {
            let (x, core) = block(&mut s, &mut d);
            store_pd(ch, x);
            if core != 0b1111 {
                for (l, &dl) in d.iter().enumerate() {
                    if core >> l & 1 == 0 {
                        lanes.pending.push((LANES * b + l, dl));
                    }
                }
            }
        }
        let rest = blocks.into_remainder();
        if !rest.is_empty() {
            let (x, core) = block(&mut s, &mut d);
            let mut tmp = [0.0; LANES];
            store_pd(&mut tmp, x);
            rest.copy_from_slice(&tmp[..rest.len()]);
            for (l, &dl) in d.iter().enumerate().take(rest.len()) {
                if core >> l & 1 == 0 {
                    lanes.pending.push((whole + l, dl));
                }
            }
        }
        for (w, v) in s.into_iter().enumerate() {
            store(&mut lanes.s[w], v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_xoshiro::Xoshiro256PlusPlus;

    #[test]
    fn each_lane_is_a_xoshiro256plusplus_stream() {
        // Lane l with the state (s0[l], s1[l], s2[l], s3[l]) is the reference generator with
        // that state: rand_xoshiro seeds from 32 little-endian bytes in that word order.
        let mut seed = Xoshiro256PlusPlus::seed_from_u64(5);
        let mut lanes = LaneRng::from_rng(&mut seed);
        let mut refs: Vec<Xoshiro256PlusPlus> = (0..LANES)
            .map(|l| {
                let mut bytes = [0u8; 32];
                for w in 0..4 {
                    bytes[8 * w..8 * w + 8].copy_from_slice(&lanes.s[w][l].to_le_bytes());
                }
                Xoshiro256PlusPlus::from_seed(bytes)
            })
            .collect();
        for _ in 0..1000 {
            let v = lanes.step();
            for (l, r) in refs.iter_mut().enumerate() {
                assert_eq!(v[l], r.next_u64());
            }
        }
    }

    #[test]
    fn the_vector_deviates_are_the_scalar_ones_bit_for_bit() {
        let mut a = LaneRng::from_rng(&mut Xoshiro256PlusPlus::seed_from_u64(3));
        let mut b = a.clone();
        // An odd length, so that the remainder block is compared too.
        let (mut x, mut y) = (vec![0.0; 100_003], vec![0.0; 100_003]);
        a.fill_normal(&mut x);
        b.fill_normal_scalar(&mut y);
        for (i, (x, y)) in x.iter().zip(&y).enumerate() {
            assert_eq!(x.to_bits(), y.to_bits(), "deviate {i}: {x} against {y}");
        }
        assert_eq!(a.step(), b.step());
    }

    #[test]
    fn the_vector_guided_fill_is_the_scalar_one() {
        // A guide with marks in it, and an offset that wraps.
        let guide: Vec<u16> = (0..(1u32 << GUIDE_BITS))
            .map(|i| {
                if i % 37 == 5 {
                    GUIDE_MARK
                } else {
                    (i * 7 % 90) as u16
                }
            })
            .collect();
        let mut a = LaneRng::from_rng(&mut Xoshiro256PlusPlus::seed_from_u64(9));
        let mut b = a.clone();
        let (mut x, mut y) = (vec![0u16; 16 * 6_001], vec![0u16; 16 * 6_001]);
        let (mut mx, mut my) = (Vec::new(), Vec::new());
        a.fill_guided(&guide, 65_500, &mut x, &mut mx);
        b.fill_guided_scalar(&guide, 65_500, &mut y, &mut my);
        assert_eq!(x, y);
        assert_eq!(mx, my);
        assert!(mx.len() > 1000, "{} marked blocks", mx.len());
        // Each pixel is the entry its field names, and the marks are the blocks with one.
        let mut c = LaneRng::from_rng(&mut Xoshiro256PlusPlus::seed_from_u64(9));
        let mut marks = mx.iter();
        for (n, block) in x.chunks_exact(GUIDED_PER_STEP).enumerate() {
            let d = c.step();
            let entries: Vec<u16> = (0..GUIDED_PER_STEP)
                .map(|p| guide[guided_index(&d, p)])
                .collect();
            for (p, &e) in entries.iter().enumerate() {
                assert_eq!(block[p], 65_500u16.wrapping_add(e));
            }
            let m = (0..GUIDED_PER_STEP)
                .fold(0u16, |m, p| m | (u16::from(entries[p] == GUIDE_MARK) << p));
            if m != 0 {
                assert_eq!(marks.next(), Some(&(n, d, m)));
            }
        }
        assert_eq!(marks.next(), None);
        assert_eq!(a.step(), b.step());
    }

    #[test]
    fn the_ziggurat_layers_have_equal_areas_and_close() {
        let z = ziggurat();
        let (x, f) = (&z.x, &z.f);
        let n = ZIG_LAYERS;
        // Layer 0: the strip under f(R) plus the tail, V in all; layers 1..N: rectangles.
        let tail =
            (std::f64::consts::PI / 2.0).sqrt() * libm::erfc(x[1] / std::f64::consts::SQRT_2);
        let v = x[1] * f[1] + tail;
        assert!((x[0] * f[1] - v).abs() < 1e-15 * v);
        for i in 1..n {
            let area = x[i] * (f[i + 1] - f[i]);
            // 1e-12: the recursion's rounding over the layers. The top layer closes only as
            // well as the bisection resolves R: the recursion amplifies R's last bit to about
            // 2e-12 of the top layer's area (measured 1.6e-12 at 1024 layers), so it gets 1e-11.
            // Either way the layers' probabilities are wrong by under 1e-14 of 1/N.
            let tol = if i + 1 == n { 1e-11 } else { 1e-12 };
            assert!((area - v).abs() < tol * v, "layer {i}: {area} against {v}");
        }
        assert!(x[n] == 0.0 && f[n] == 1.0);
        // The construction against the literature: R for 256 layers is 3.6541528853610088
        // (Marsaglia & Tsang 2000).
        let r256 = Ziggurat::with_layers(256).x[1];
        assert!((r256 - 3.654_152_885_361_009).abs() < 1e-12, "R = {r256}");
        // The core's share of the draws: Σ x_{i+1}/x_i / N.
        let core = (0..n).map(|i| x[i + 1] / x[i]).sum::<f64>() / n as f64;
        eprintln!("{n} layers: R = {}, core {core:.5}", x[1]);
        assert!(core > 0.995, "core {core}");
    }

    #[test]
    fn the_deviates_are_standard_normal() {
        let n = 2_000_000;
        let mut lanes = LaneRng::from_rng(&mut Xoshiro256PlusPlus::seed_from_u64(9));
        let mut z = vec![0.0; n + 3];
        lanes.fill_normal(&mut z);
        let z = &z[..n];
        let mean = z.iter().sum::<f64>() / n as f64;
        let var = z.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
        let kurt = z.iter().map(|v| (v - mean).powi(4)).sum::<f64>() / (n as f64 * var * var);
        // Standard errors at n = 2·10⁶: mean 7·10⁻⁴, variance 1·10⁻³, kurtosis 1.7·10⁻³;
        // the bounds are 5 of them.
        assert!(mean.abs() < 3.5e-3, "mean {mean}");
        assert!((var - 1.0).abs() < 5e-3, "variance {var}");
        assert!((kurt - 3.0).abs() < 0.06, "kurtosis {kurt}");
        // χ² over 40 bins of 0.2 on [−4, 4] plus the two tails, against Φ.
        let phi = |x: f64| 0.5 * libm::erfc(-x / std::f64::consts::SQRT_2);
        let edges: Vec<f64> = (0..=40).map(|k| -4.0 + 0.2 * k as f64).collect();
        let mut counts = vec![0u64; 42];
        for &v in z {
            let k = if v < -4.0 {
                0
            } else if v >= 4.0 {
                41
            } else {
                1 + (((v + 4.0) / 0.2) as usize).min(39)
            };
            counts[k] += 1;
        }
        let mut x2 = 0.0;
        for (k, &c) in counts.iter().enumerate() {
            let p = match k {
                0 => phi(-4.0),
                41 => 1.0 - phi(4.0),
                _ => phi(edges[k]) - phi(edges[k - 1]),
            };
            let e = p * n as f64;
            x2 += (c as f64 - e).powi(2) / e;
        }
        // 41 degrees of freedom: mean 41, sd 9; 5 sd.
        assert!(x2 < 41.0 + 5.0 * 82f64.sqrt(), "χ² {x2}");
        // The tail beyond R (the slow path's layer 0): 2Φ(−R) n, about 108 at R = 4.04.
        let r = ziggurat().x[1];
        let beyond = z.iter().filter(|v| v.abs() > r).count() as f64;
        let want = 2.0 * phi(-r) * n as f64;
        assert!(
            (beyond - want).abs() < 5.0 * want.sqrt(),
            "{beyond} beyond R, {want} expected"
        );
        // Consecutive deviates are uncorrelated (the slow path's extra draws included).
        let lag1 = z.windows(2).map(|w| w[0] * w[1]).sum::<f64>() / (n - 1) as f64;
        assert!(
            lag1.abs() < 5.0 / (n as f64).sqrt(),
            "lag-1 correlation {lag1}"
        );
    }
}
