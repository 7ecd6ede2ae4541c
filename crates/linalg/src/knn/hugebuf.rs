//! Database storage on 2 MiB-aligned memory advised for transparent huge pages.
//!
//! Streaming a database of hundreds of MB through 4 KiB pages costs a TLB miss every 4 KiB, and
//! the hardware prefetchers stop at each page boundary; under virtualisation (nested page tables)
//! that halves or worse the read bandwidth a core gets (measured here: ~10 GB/s on 4 KiB pages,
//! 20-28 GB/s on huge pages, one core). Single-query search is bandwidth-bound, so the database
//! should live in a [`HugeBuf`]. On Linux with THP in `madvise` or `always` mode the kernel backs
//! it with huge pages; elsewhere it is an ordinary aligned allocation.

use std::alloc::{alloc, dealloc, Layout};
use std::ops::{Deref, DerefMut};

/// A fixed-length, zero-initialised buffer of `T` on huge-page-advised memory.
pub struct HugeBuf<T: Copy> {
    ptr: *mut T,
    len: usize,
    layout: Option<Layout>,
}

// SAFETY: HugeBuf owns its memory exclusively, like Vec<T>.
unsafe impl<T: Copy + Send> Send for HugeBuf<T> {}
unsafe impl<T: Copy + Sync> Sync for HugeBuf<T> {}

const HUGE: usize = 1 << 21;

impl<T: Copy> HugeBuf<T> {
    /// `len` zero bytes' worth of `T` (so `T` must be valid as all-zero bits: f32, f16, ints).
    pub fn zeroed(len: usize) -> Self {
        let bytes = len.checked_mul(std::mem::size_of::<T>()).expect("size overflow");
        if bytes == 0 {
            return HugeBuf { ptr: std::ptr::NonNull::dangling().as_ptr(), len, layout: None };
        }
        let layout = Layout::from_size_align(bytes.div_ceil(HUGE) * HUGE, HUGE.max(std::mem::align_of::<T>())).expect("layout");
        // Not alloc_zeroed: it may touch (fault in) the pages before the advice below is given,
        // and pages already faulted in stay small.
        // SAFETY: non-zero size.
        let ptr = unsafe { alloc(layout) } as *mut T;
        if ptr.is_null() {
            std::alloc::handle_alloc_error(layout);
        }
        #[cfg(target_os = "linux")]
        // SAFETY: the range is our own allocation. Advice only; failure is harmless.
        unsafe {
            libc::madvise(ptr as *mut libc::c_void, layout.size(), libc::MADV_HUGEPAGE);
        }
        // SAFETY: the allocation holds layout.size() >= bytes bytes.
        unsafe { std::ptr::write_bytes(ptr as *mut u8, 0, layout.size()) };
        HugeBuf { ptr, len, layout: Some(layout) }
    }

    /// A copy of `src`.
    pub fn from_slice(src: &[T]) -> Self {
        let mut b = Self::zeroed(src.len());
        b.copy_from_slice(src);
        b
    }

    /// Elements the current allocation holds without moving.
    pub fn capacity(&self) -> usize {
        match (self.layout, std::mem::size_of::<T>()) {
            (None, _) | (_, 0) => 0,
            (Some(l), s) => l.size() / s,
        }
    }

    /// Appends `src`, moving to a larger allocation (at least double) when it does not fit, so a
    /// database grown batch by batch stays one contiguous huge-page buffer at amortised O(1) cost.
    pub fn extend_from_slice(&mut self, src: &[T]) {
        let need = self.len + src.len();
        if need > self.capacity() {
            let mut grown = Self::zeroed(need.max(2 * self.capacity()));
            grown[..self.len].copy_from_slice(self);
            grown.len = self.len;
            *self = grown;
        }
        // SAFETY: capacity >= need; the tail is zero-initialised memory of our allocation.
        unsafe { std::ptr::copy_nonoverlapping(src.as_ptr(), self.ptr.add(self.len), src.len()) };
        self.len = need;
    }
}

impl<T: Copy> Clone for HugeBuf<T> {
    fn clone(&self) -> Self {
        Self::from_slice(self)
    }
}

impl<T: Copy> From<Vec<T>> for HugeBuf<T> {
    fn from(v: Vec<T>) -> Self {
        Self::from_slice(&v)
    }
}

impl<T: Copy> Deref for HugeBuf<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        // SAFETY: ptr is valid for len initialised elements (or dangling with len 0).
        unsafe { std::slice::from_raw_parts(self.ptr, self.len) }
    }
}

impl<T: Copy> DerefMut for HugeBuf<T> {
    fn deref_mut(&mut self) -> &mut [T] {
        // SAFETY: as above, and we hold the only reference.
        unsafe { std::slice::from_raw_parts_mut(self.ptr, self.len) }
    }
}

impl<T: Copy> Drop for HugeBuf<T> {
    fn drop(&mut self) {
        if let Some(l) = self.layout {
            // SAFETY: allocated with this layout in `zeroed`.
            unsafe { dealloc(self.ptr as *mut u8, l) }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zeroed_copy_and_empty() {
        let b: HugeBuf<f32> = HugeBuf::zeroed(3_000_000);
        assert_eq!(b.len(), 3_000_000);
        assert!(b.iter().all(|&x| x == 0.0));
        assert_eq!(b.as_ptr() as usize % (1 << 21), 0);
        let src: Vec<half::f16> = (0..1000).map(|i| half::f16::from_f32(i as f32)).collect();
        let h = HugeBuf::from_slice(&src);
        assert_eq!(&h[..], &src[..]);
        let e: HugeBuf<u8> = HugeBuf::zeroed(0);
        assert!(e.is_empty());
    }

    #[test]
    fn grows_in_place_and_by_moving() {
        let mut b: HugeBuf<u32> = HugeBuf::zeroed(0);
        let mut want = Vec::new();
        for i in 0..2000u32 {
            let run: Vec<u32> = (0..(i % 700)).map(|j| i * 1000 + j).collect();
            b.extend_from_slice(&run);
            want.extend_from_slice(&run);
        }
        assert_eq!(&b[..], &want[..]);
        assert!(b.capacity() >= b.len());
        assert_eq!(b.as_ptr() as usize % (1 << 21), 0);
        assert_eq!(&b.clone()[..], &want[..]);
    }
}
