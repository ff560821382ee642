//! Copies between private memory and memory that another thread writes at
//! the same time: the online ring's columns, which the ingest thread
//! overwrites while sampler workers copy items out of them (the seqlock
//! pattern of `ring`).
//!
//! Rust's memory model (C++20's) makes a racing non-atomic access
//! undefined behaviour even when its value is thrown away, and it also
//! forbids racing atomic accesses of different sizes to the same bytes.
//! So both sides of the ring touch its columns only through [`load`],
//! [`load_u32`] and [`store`], whose effect is that of relaxed atomic
//! accesses of one shape: the aligned 8-byte words that overlap the bytes
//! copied. This is C++'s proposed byte-wise atomic memcpy (P1478) at the
//! grain of a word. Whether a copy was torn is decided after it, from the
//! ring's cursors and slot stamps, never from the bytes themselves.
//!
//! A relaxed 8-byte load or store is a plain `mov` on x86-64, but the
//! compiler does not vectorise a loop of them: frames copied so ran at
//! about 70% of `memcpy`'s speed (`raed bench`, pixel ring items; state
//! ring items at about 80%). So on x86-64 the reads are inline assembly (16, 8, 4
//! and 1-byte loads, and one `rep movsb` from `REP` bytes, which the CPU
//! runs at `memcpy`'s speed), and so are the writer's large copies. An
//! `asm!` block does what the Rust code it stands for would do: here,
//! relaxed atomic accesses of the aligned words its bytes overlap (as the
//! word loops below do), an effect it has on every byte the other side can
//! see: a load's extra bytes are not observable, and a partial end word is
//! stored by one thread only, so its other bytes keep their values either
//! way.

use std::sync::atomic::{AtomicU64, Ordering::Relaxed};

const WORD: usize = 8;

/// The aligned word at `p`.
///
/// # Safety
/// `p` is 8-aligned, and the 8 bytes there stay mapped for `'a` and are
/// accessed only atomically, as whole words, while others may access them.
unsafe fn word<'a>(p: *const u8) -> &'a AtomicU64 {
    // SAFETY: aligned and live (the caller's contract); only loads go
    // through a word of a read-only mapping.
    unsafe { AtomicU64::from_ptr(p as *mut u64) }
}

/// Copies of this many bytes or more are one `rep movsb` (x86-64), which
/// below it loses to single loads (a 96-byte item: 2.1 GB/s against 3.7
/// on this machine's EPYC, `memcpy` 4.1).
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
const REP: usize = 512;

/// x86-64's loads and copies in inline assembly. Each block's effect is
/// that of relaxed atomic loads (or stores, for `rep movsb` standing for
/// [`store`]) of the aligned words its bytes overlap.
#[cfg(target_arch = "x86_64")]
mod asm {
    use std::arch::asm;
    use std::arch::x86_64::__m128i;

    /// `n` bytes from `src` to `dst`, forwards.
    ///
    /// # Safety
    /// Both ranges are valid for the copy, as [`super::load`] or
    /// [`super::store`] (whichever it stands for) requires.
    #[inline]
    pub(super) unsafe fn rep_movsb(dst: *mut u8, src: *const u8, n: usize) {
        // SAFETY: rcx bytes from rsi to rdi, forwards (the ABI keeps the
        // direction flag clear); both ranges valid (the contract).
        unsafe {
            asm!(
                "rep movsb",
                inout("rcx") n => _,
                inout("rdi") dst => _,
                inout("rsi") src => _,
                options(nostack, preserves_flags)
            )
        };
    }

    // The loads below are `readonly` (they write no memory, so the
    // compiler keeps its registers across them), but not `pure`, so none
    // is merged with another or moved out of its place before the
    // check that follows the copy.

    /// The 16 bytes at `p`, unaligned.
    ///
    /// # Safety
    /// The aligned words they overlap are mapped and touched only through
    /// this module.
    #[inline(always)]
    pub(super) unsafe fn load16(p: *const u8) -> __m128i {
        let v;
        // SAFETY: an unaligned SSE2 load (baseline on x86-64) of readable
        // bytes (the contract).
        unsafe {
            asm!("movdqu {v}, xmmword ptr [{p}]", p = in(reg) p, v = out(xmm_reg) v,
                options(readonly, nostack, preserves_flags))
        };
        v
    }

    /// The 8 bytes at `p`, unaligned. Safety: as for [`load16`].
    #[inline(always)]
    pub(super) unsafe fn load8(p: *const u8) -> u64 {
        let v;
        // SAFETY: as for `load16`.
        unsafe {
            asm!("mov {v}, qword ptr [{p}]", p = in(reg) p, v = out(reg) v,
                options(readonly, nostack, preserves_flags))
        };
        v
    }

    /// The 4 bytes at `p`, unaligned. Safety: as for [`load16`].
    #[inline(always)]
    pub(super) unsafe fn load4(p: *const u8) -> u32 {
        let v;
        // SAFETY: as for `load16`.
        unsafe {
            asm!("mov {v:e}, dword ptr [{p}]", p = in(reg) p, v = out(reg) v,
                options(readonly, nostack, preserves_flags))
        };
        v
    }

    /// The byte at `p`. Safety: as for [`load16`].
    #[inline(always)]
    pub(super) unsafe fn load1(p: *const u8) -> u8 {
        let v;
        // SAFETY: as for `load16`.
        unsafe {
            asm!("mov {v}, byte ptr [{p}]", p = in(reg) p, v = out(reg_byte) v,
                options(readonly, nostack, preserves_flags))
        };
        v
    }

    /// [`super::load`]: one `rep movsb` from [`super::REP`] bytes, else
    /// 16, 8, 4 and 1-byte loads.
    ///
    /// # Safety
    /// As for [`super::load`].
    #[inline]
    pub(super) unsafe fn load(dst: *mut u8, src: *const u8, n: usize) {
        if n >= super::REP {
            // SAFETY: the contract.
            return unsafe { rep_movsb(dst, src, n) };
        }
        // Each step of k bytes has `done + k <= n`, so its load lies in
        // `src..src + n` and its store in `dst..dst + n` (the contract).
        let mut done = 0;
        while n - done >= 16 {
            // SAFETY: a 16-byte step, as above.
            unsafe { dst.add(done).cast::<__m128i>().write_unaligned(load16(src.add(done))) };
            done += 16;
        }
        if n - done >= 8 {
            // SAFETY: an 8-byte step, as above.
            unsafe { dst.add(done).cast::<u64>().write_unaligned(load8(src.add(done))) };
            done += 8;
        }
        if n - done >= 4 {
            // SAFETY: a 4-byte step, as above.
            unsafe { dst.add(done).cast::<u32>().write_unaligned(load4(src.add(done))) };
            done += 4;
        }
        while done < n {
            // SAFETY: a 1-byte step, as above.
            unsafe { dst.add(done).write(load1(src.add(done))) };
            done += 1;
        }
    }
}

/// Copies `n` bytes from shared memory at `src` into private memory at
/// `dst`.
///
/// # Safety
/// - Every aligned 8-byte word overlapping `src..src + n` is mapped and
///   readable for the call, and while others may touch it, it is touched
///   only through this module (the ring's column pages are; they start on
///   a page and end on one).
/// - `dst..dst + n` is writable, overlaps no such word, and nobody else
///   accesses it during the call.
#[inline]
pub(crate) unsafe fn load(dst: *mut u8, src: *const u8, n: usize) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: `load`'s contract.
    unsafe {
        asm::load(dst, src, n)
    };
    #[cfg(not(target_arch = "x86_64"))]
    // SAFETY: `load`'s contract.
    unsafe {
        load_words(dst, src, n)
    };
}

/// [`load`] by relaxed atomic words (what x86-64's assembly stands for).
///
/// # Safety
/// As for [`load`].
#[cfg_attr(target_arch = "x86_64", allow(dead_code))]
unsafe fn load_words(dst: *mut u8, src: *const u8, n: usize) {
    let head = src as usize % WORD;
    let mut done = 0;
    if head != 0 && n > 0 {
        // SAFETY: the word holding src[0] overlaps the range (contract).
        let w = unsafe { word(src.sub(head)) }.load(Relaxed).to_ne_bytes();
        done = (WORD - head).min(n);
        for (k, &b) in w[head..head + done].iter().enumerate() {
            // SAFETY: k < done <= n: inside dst's range.
            unsafe { dst.add(k).write(b) };
        }
    }
    while n - done >= WORD {
        // SAFETY: src + done is aligned (after the head) and its word lies
        // inside the range; dst + done..+8 is inside dst's range.
        unsafe {
            let v = word(src.add(done)).load(Relaxed);
            dst.add(done).cast::<u64>().write_unaligned(v);
        }
        done += WORD;
    }
    if done < n {
        // SAFETY: the aligned word holding the last bytes overlaps the range.
        let w = unsafe { word(src.add(done)) }.load(Relaxed).to_ne_bytes();
        for (k, &b) in w[..n - done].iter().enumerate() {
            // SAFETY: done + k < n: inside dst's range.
            unsafe { dst.add(done + k).write(b) };
        }
    }
}

/// Reads the 4 bytes at `src` of shared memory, as [`load`] would.
///
/// # Safety
/// As for [`load`] with `n` = 4.
#[inline]
pub(crate) unsafe fn load_u32(src: *const u8) -> [u8; 4] {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: the contract.
    return unsafe { asm::load4(src) }.to_ne_bytes();
    #[cfg(not(target_arch = "x86_64"))]
    {
        let mut b = [0u8; 4];
        // SAFETY: the contract, into a local.
        unsafe { load_words(b.as_mut_ptr(), src, 4) };
        b
    }
}

/// Copies `n` bytes from private memory at `src` into shared memory at
/// `dst`, which readers may be copying with [`load`] meanwhile.
///
/// # Safety
/// - Every aligned 8-byte word overlapping `dst..dst + n` is mapped
///   writable, touched only through this module, and the caller's thread
///   is the only one that stores into it: the bytes of a partial first or
///   last word outside `dst..dst + n` are rewritten with the value they
///   had.
/// - `src..src + n` is readable, private, and overlaps no such word.
#[inline]
pub(crate) unsafe fn store(dst: *mut u8, src: *const u8, n: usize) {
    #[cfg(target_arch = "x86_64")]
    if n >= REP {
        // SAFETY: `store`'s contract.
        return unsafe { asm::rep_movsb(dst, src, n) };
    }
    // SAFETY: `store`'s contract.
    unsafe { store_words(dst, src, n) };
}

/// [`store`] by relaxed atomic words.
///
/// # Safety
/// As for [`store`].
unsafe fn store_words(dst: *mut u8, src: *const u8, n: usize) {
    // Stores `k` bytes of src at byte `at` of the word at `w` (a partial
    // word), keeping the word's other bytes.
    let partial = |w: *mut u8, at: usize, src: *const u8, k: usize| {
        // SAFETY: `w` is an aligned word overlapping the range, this
        // thread its only writer (contract), so its other bytes are kept.
        let w = unsafe { word(w) };
        let mut b = w.load(Relaxed).to_ne_bytes();
        for (j, v) in b[at..at + k].iter_mut().enumerate() {
            // SAFETY: j < k, and src holds k readable bytes.
            *v = unsafe { src.add(j).read() };
        }
        w.store(u64::from_ne_bytes(b), Relaxed);
    };
    let head = dst as usize % WORD;
    let mut done = 0;
    if head != 0 && n > 0 {
        done = (WORD - head).min(n);
        // SAFETY: the word holding dst[0] is `head` bytes before it.
        partial(unsafe { dst.sub(head) }, head, src, done);
    }
    while n - done >= WORD {
        // SAFETY: dst + done is aligned and its word inside the range;
        // src + done..+8 is inside src's range.
        unsafe {
            let v = src.add(done).cast::<u64>().read_unaligned();
            word(dst.add(done)).store(v, Relaxed);
        }
        done += WORD;
    }
    if done < n {
        // SAFETY: dst + done is aligned; the last n - done bytes of src.
        partial(unsafe { dst.add(done) }, 0, unsafe { src.add(done) }, n - done);
    }
}

#[cfg(test)]
mod tests {
    use super::{load, load_u32, load_words, store, store_words, REP};

    type Copy = unsafe fn(*mut u8, *const u8, usize);

    /// Every offset and length around a word, an SSE block and [`REP`],
    /// against `copy_from_slice`, both ways, with the bytes around the
    /// range untouched: the copies as used, and their word loops alone.
    #[test]
    fn copies_equal_memcpy_at_every_alignment_and_keep_their_neighbours() {
        let pattern: Vec<u8> = (0..576u32).map(|i| (i * 37 + 11) as u8).collect();
        // u64 storage, so that offset 0 is 8-aligned.
        let mut shared = [0u64; 72];
        let pairs: [(Copy, Copy); 2] = [(store, load), (store_words, load_words)];
        for (put, get) in pairs {
            for off in 0..17 {
                for n in (0..40).chain(REP - 20..REP + 20) {
                    shared.iter_mut().for_each(|w| *w = u64::MAX);
                    let base = shared.as_mut_ptr().cast::<u8>();
                    // SAFETY: off + n < 576 bytes of `shared`, all of it
                    // this thread's; `pattern` is a separate buffer.
                    unsafe { put(base.add(off), pattern.as_ptr(), n) };
                    let got: Vec<u8> = shared.iter().flat_map(|w| w.to_ne_bytes()).collect();
                    assert_eq!(&got[off..off + n], &pattern[..n], "store off {off} n {n}");
                    assert!(got[..off].iter().chain(&got[off + n..]).all(|&b| b == 0xff));
                    let mut out = vec![0u8; n + 2];
                    // SAFETY: as above; `out` holds n + 2 bytes.
                    unsafe { get(out.as_mut_ptr().add(1), base.add(off), n) };
                    assert_eq!(&out[1..=n], &pattern[..n], "load off {off} n {n}");
                    assert_eq!((out[0], out[n + 1]), (0, 0));
                }
            }
        }
        let bytes: Vec<u8> = shared.iter().flat_map(|w| w.to_ne_bytes()).collect();
        for off in 0..16 {
            // SAFETY: 4 bytes inside `shared`, this thread's.
            let v = unsafe { load_u32(shared.as_ptr().cast::<u8>().add(off)) };
            assert_eq!(v, bytes[off..off + 4], "load_u32 at {off}");
        }
    }
}
