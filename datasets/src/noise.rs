//! Fast random streams for the twin camera's sensor noise, written so that a loop over them
//! vectorises: four independent xoshiro256++ generators side by side ([`LaneRng`], one per
//! 64-bit lane) and standard normal deviates by the Box–Muller transform
//! ([`LaneRng::fill_normal`]) with its logarithm, sine and cosine in plain arithmetic (series
//! to 10⁻¹³, no branch, and no libm call where the CPU has FMA).
//!
//! Box–Muller (Box & Muller 1958): for u₁ uniform on (0, 1] and θ uniform on [0, 2π),
//! `√(−2 ln u₁) (cos θ, sin θ)` are two independent N(0, 1) deviates. Here u₁ has 52 random
//! bits (so the radius reaches 8.5σ; the mass beyond is 2·10⁻¹⁷), and θ is drawn as
//! φ ∈ [0, π/4) from 52 bits with three more bits for the octant (swap cos and sin, and the
//! two signs), which is uniform on the circle. Each deviate costs one 64-bit draw.

use rand::RngCore;

/// Generators side by side.
pub const LANES: usize = 4;

/// Four xoshiro256++ generators (Blackman & Vigna 2018), their states interleaved so that one
/// step of all four is a handful of vector instructions. Seeded from another generator, so a
/// frame's draws are a function of the seed of the run.
#[derive(Debug, Clone)]
pub struct LaneRng {
    s: [[u64; LANES]; 4],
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
        Self { s }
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

    /// Fill `out` with independent standard normal deviates, eight from each two steps
    /// (an odd remainder draws a whole block and keeps part of it).
    #[inline(always)]
    pub fn fill_normal(&mut self, out: &mut [f64]) {
        #[cfg(target_arch = "x86_64")]
        if avx2::fill_normal(self, out) {
            return;
        }
        self.fill_normal_scalar(out);
    }

    /// [`Self::fill_normal`] one lane at a time (the reference of the AVX2 copy).
    #[inline(always)]
    pub fn fill_normal_scalar(&mut self, out: &mut [f64]) {
        let mut chunks = out.chunks_exact_mut(2 * LANES);
        for c in &mut chunks {
            c.copy_from_slice(&self.normal_block());
        }
        let rest = chunks.into_remainder();
        if !rest.is_empty() {
            let n = rest.len();
            rest.copy_from_slice(&self.normal_block()[..n]);
        }
    }

    #[inline(always)]
    fn normal_block(&mut self) -> [f64; 2 * LANES] {
        let (a, b) = (self.step(), self.step());
        let mut z = [0.0; 2 * LANES];
        for l in 0..LANES {
            let (c, s) = box_muller(a[l], b[l]);
            z[l] = c;
            z[LANES + l] = s;
        }
        z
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

/// Two standard normal deviates from two 64-bit draws (the module's Box–Muller).
#[inline(always)]
pub fn box_muller(a: u64, b: u64) -> (f64, f64) {
    // u₁ ∈ (0, 1] in steps of 2⁻⁵².
    let u1 = 2.0 - one_to_two(a);
    let r = (-2.0 * ln_unit(u1)).sqrt();
    // φ ∈ [0, π/4) from b's top 52 bits; its low three bits pick the octant.
    let phi = (one_to_two(b) - 1.0) * std::f64::consts::FRAC_PI_4;
    let (c, s) = sin_cos_octant(phi);
    let (c, s) = if b & 1 != 0 { (s, c) } else { (c, s) };
    let c = if b & 2 != 0 { -c } else { c };
    let s = if b & 4 != 0 { -s } else { s };
    (r * c, r * s)
}

/// ln u for u in (0, 1], by u = 2ᵉ m with m ∈ [√½, √2) and
/// ln m = 2 atanh s = 2 (s + s³/3 + s⁵/5 + …), s = (m − 1)/(m + 1), |s| ≤ 0.172, to s¹⁵
/// (the next term is below 2·10⁻¹⁴; a deviate's error is below 10⁻¹³, which moves a
/// pixel's rounded count with a probability of that order). Horner by fused multiply-add.
#[inline(always)]
pub fn ln_unit(u: f64) -> f64 {
    let bits = u.to_bits();
    // The biased exponent as an f64 without an integer conversion (no AVX2 instruction for
    // i64 → f64): 2⁵² + k has k in its mantissa.
    const TWO52: f64 = 4_503_599_627_370_496.0;
    let biased = f64::from_bits((bits >> 52) | TWO52.to_bits()) - TWO52;
    let m = f64::from_bits((bits & 0x000F_FFFF_FFFF_FFFF) | ONE_BITS);
    let high = m > std::f64::consts::SQRT_2;
    let m = if high { 0.5 * m } else { m };
    let e = biased - 1023.0 + if high { 1.0 } else { 0.0 };
    let s = (m - 1.0) / (m + 1.0);
    let w = s * s;
    let mut p: f64 = 1.0 / 15.0;
    for k in (0..7).rev() {
        p = p.mul_add(w, 1.0 / (2 * k + 1) as f64);
    }
    e * std::f64::consts::LN_2 + 2.0 * s * p
}

/// cos φ = Σ (−w)ᵏ/(2k)! and sin φ = φ Σ (−w)ᵏ/(2k+1)!, w = φ²: the coefficients.
const COS: [f64; 8] = [
    1.0,
    -1.0 / 2.0,
    1.0 / 24.0,
    -1.0 / 720.0,
    1.0 / 40_320.0,
    -1.0 / 3_628_800.0,
    1.0 / 479_001_600.0,
    -1.0 / 87_178_291_200.0,
];
/// See [`COS`].
const SIN: [f64; 7] = [
    1.0,
    -1.0 / 6.0,
    1.0 / 120.0,
    -1.0 / 5_040.0,
    1.0 / 362_880.0,
    -1.0 / 39_916_800.0,
    1.0 / 6_227_020_800.0,
];
/// (cos φ, sin φ) for φ in [0, π/4], by their Taylor series to φ¹⁴ and φ¹³ (the next terms
/// are below 10⁻¹⁵ and 2·10⁻¹⁴ there), Horner by fused multiply-add.
#[inline(always)]
pub fn sin_cos_octant(phi: f64) -> (f64, f64) {
    let w = phi * phi;
    let mut c = COS[7];
    for &k in COS[..7].iter().rev() {
        c = c.mul_add(w, k);
    }
    let mut s = SIN[6];
    for &k in SIN[..6].iter().rev() {
        s = s.mul_add(w, k);
    }
    (c, phi * s)
}

/// Whether this CPU has AVX2 and FMA, which the crate's vector copies are compiled for.
#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx2_fma() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

/// [`LaneRng::fill_normal`] in AVX2 intrinsics: the same draws and the same operations in the
/// same order (the same fused multiply-adds), so the same bits as [`LaneRng::fill_normal_scalar`]
/// (tested), four lanes at a time.
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{
        has_avx2_fma, LaneRng, MarkedBlock, GUIDED_PER_STEP, GUIDE_BITS, GUIDE_MARK, LANES,
        ONE_BITS,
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

    /// `box_muller` of four pairs of draws.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn box_muller(a: __m256i, b: __m256i) -> (__m256d, __m256d) {
        let one = _mm256_set1_epi64x(ONE_BITS as i64);
        let one_to_two =
            |x: __m256i| _mm256_castsi256_pd(_mm256_or_si256(_mm256_srli_epi64::<12>(x), one));
        let c = _mm256_set1_pd;
        // ln u₁ (`ln_unit`).
        let u1 = _mm256_sub_pd(c(2.0), one_to_two(a));
        let bits = _mm256_castpd_si256(u1);
        const TWO52: f64 = 4_503_599_627_370_496.0;
        let biased = _mm256_sub_pd(
            _mm256_castsi256_pd(_mm256_or_si256(
                _mm256_srli_epi64::<52>(bits),
                _mm256_set1_epi64x(TWO52.to_bits() as i64),
            )),
            c(TWO52),
        );
        let m = _mm256_castsi256_pd(_mm256_or_si256(
            _mm256_and_si256(bits, _mm256_set1_epi64x(0x000F_FFFF_FFFF_FFFF)),
            one,
        ));
        let high = _mm256_cmp_pd::<_CMP_GT_OQ>(m, c(std::f64::consts::SQRT_2));
        let m = _mm256_blendv_pd(m, _mm256_mul_pd(c(0.5), m), high);
        let e = _mm256_add_pd(
            _mm256_sub_pd(biased, c(1023.0)),
            _mm256_and_pd(high, c(1.0)),
        );
        let s = _mm256_div_pd(_mm256_sub_pd(m, c(1.0)), _mm256_add_pd(m, c(1.0)));
        let w = _mm256_mul_pd(s, s);
        let mut p = c(1.0 / 15.0);
        for k in (0..7).rev() {
            p = _mm256_fmadd_pd(p, w, c(1.0 / (2 * k + 1) as f64));
        }
        let ln = _mm256_add_pd(
            _mm256_mul_pd(e, c(std::f64::consts::LN_2)),
            _mm256_mul_pd(_mm256_mul_pd(c(2.0), s), p),
        );
        let r = _mm256_sqrt_pd(_mm256_mul_pd(c(-2.0), ln));
        // The angle (`sin_cos_octant` and the octant bits).
        let phi = _mm256_mul_pd(
            _mm256_sub_pd(one_to_two(b), c(1.0)),
            c(std::f64::consts::FRAC_PI_4),
        );
        let w = _mm256_mul_pd(phi, phi);
        let mut cs = c(super::COS[7]);
        for &k in super::COS[..7].iter().rev() {
            cs = _mm256_fmadd_pd(cs, w, c(k));
        }
        let mut sn = c(super::SIN[6]);
        for &k in super::SIN[..6].iter().rev() {
            sn = _mm256_fmadd_pd(sn, w, c(k));
        }
        let sn = _mm256_mul_pd(phi, sn);
        let bit = |k: i64| {
            let m = _mm256_set1_epi64x(k);
            _mm256_castsi256_pd(_mm256_cmpeq_epi64(_mm256_and_si256(b, m), m))
        };
        let swap = bit(1);
        let (cs, sn) = (
            _mm256_blendv_pd(cs, sn, swap),
            _mm256_blendv_pd(sn, cs, swap),
        );
        let sign = c(-0.0);
        let cs = _mm256_xor_pd(cs, _mm256_and_pd(bit(2), sign));
        let sn = _mm256_xor_pd(sn, _mm256_and_pd(bit(4), sign));
        (_mm256_mul_pd(r, cs), _mm256_mul_pd(r, sn))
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
        let mut s = [
            load(&lanes.s[0]),
            load(&lanes.s[1]),
            load(&lanes.s[2]),
            load(&lanes.s[3]),
        ];
        // Two blocks per iteration, so that their long chains (a division, a square root
        // and two series each) overlap.
        let mut pairs = out.chunks_exact_mut(4 * LANES);
        for ch in &mut pairs {
            let (a0, b0) = (next(&mut s), next(&mut s));
            let (a1, b1) = (next(&mut s), next(&mut s));
            let (z0, z1) = box_muller(a0, b0);
            let (z2, z3) = box_muller(a1, b1);
            store_pd(&mut ch[..LANES], z0);
            store_pd(&mut ch[LANES..2 * LANES], z1);
            store_pd(&mut ch[2 * LANES..3 * LANES], z2);
            store_pd(&mut ch[3 * LANES..], z3);
        }
        let mut chunks = pairs.into_remainder().chunks_exact_mut(2 * LANES);
        for ch in &mut chunks {
            let a = next(&mut s);
            let b = next(&mut s);
            let (z0, z1) = box_muller(a, b);
            store_pd(&mut ch[..LANES], z0);
            store_pd(&mut ch[LANES..], z1);
        }
        let rest = chunks.into_remainder();
        if !rest.is_empty() {
            let a = next(&mut s);
            let b = next(&mut s);
            let (z0, z1) = box_muller(a, b);
            let mut block = [0.0; 2 * LANES];
            store_pd(&mut block[..LANES], z0);
            store_pd(&mut block[LANES..], z1);
            let n = rest.len();
            rest.copy_from_slice(&block[..n]);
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
    fn the_series_match_libm() {
        // Over (0, 1]: the worst error of ln, absolute, near 1 and relative elsewhere.
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
        let mut worst_ln = 0.0f64;
        for i in 0..200_000 {
            let u = if i < 100 {
                2f64.powi(-(i % 53)) // powers of two, the exponent's edges
            } else {
                2.0 - one_to_two(rng.next_u64())
            };
            let (got, want) = (ln_unit(u), u.ln());
            worst_ln = worst_ln.max((got - want).abs() / want.abs().max(1e-3));
        }
        assert!(worst_ln < 1e-13, "ln: {worst_ln:e}");
        let mut worst_trig = 0.0f64;
        for i in 0..=100_000 {
            let phi = std::f64::consts::FRAC_PI_4 * i as f64 / 100_000.0;
            let (c, s) = sin_cos_octant(phi);
            worst_trig = worst_trig
                .max((c - phi.cos()).abs())
                .max((s - phi.sin()).abs());
        }
        assert!(worst_trig < 3e-14, "sin/cos: {worst_trig:e}");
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
        // The pairs are uncorrelated (cos and sin of one angle).
        let mut lanes = LaneRng::from_rng(&mut Xoshiro256PlusPlus::seed_from_u64(10));
        let mut sum_xy = 0.0;
        for _ in 0..n / 8 {
            let b = lanes.normal_block();
            for l in 0..LANES {
                sum_xy += b[l] * b[LANES + l];
            }
        }
        let corr = sum_xy / (n / 2) as f64;
        assert!(
            corr.abs() < 5.0 / ((n / 2) as f64).sqrt(),
            "correlation {corr}"
        );
    }
}
