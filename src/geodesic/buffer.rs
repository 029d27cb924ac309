//! Large zero-filled work and output buffers. A solve touches some 40 MB of
//! fresh grid arrays; with 4 KB pages that is about 10 000 page faults per
//! frame (measured: a third of a warm solve's CPU time went to the kernel).
//! Asking for transparent huge pages makes it one fault per 2 MB.

/// `n` copies of `zero` (a zero bit pattern, so the allocation is a calloc
/// whose pages are not touched yet), with the kernel advised to back the
/// buffer with transparent huge pages where it can.
pub fn zeroed<T: Copy>(n: usize, zero: T) -> Vec<T> {
    let v = vec![zero; n];
    advise_huge_pages(&v);
    v
}

/// Resizes `v` to `n` copies of `zero`, with fresh huge-page-advised memory
/// when it has to grow (the old contents are dropped).
pub fn reset<T: Copy>(v: &mut Vec<T>, n: usize, zero: T) {
    if v.capacity() < n {
        *v = zeroed(n, zero);
    } else {
        v.clear();
        v.resize(n, zero);
    }
}

/// Empties `v` and makes room for `n` values, with fresh huge-page-advised
/// memory when it has to grow.
pub fn reserve<T>(v: &mut Vec<T>, n: usize) {
    v.clear();
    if v.capacity() < n {
        *v = Vec::with_capacity(n);
        let spare = v.spare_capacity_mut();
        advise_huge_pages(spare);
    }
}

#[cfg(target_os = "linux")]
fn advise_huge_pages<T>(v: &[T]) {
    const PAGE: usize = 4096;
    let bytes = std::mem::size_of_val(v);
    if bytes < 2 << 20 {
        return;
    }
    let start = v.as_ptr() as usize;
    let aligned = start.next_multiple_of(PAGE);
    let end = (start + bytes) / PAGE * PAGE;
    if end > aligned {
        // SAFETY: the range lies inside the live allocation of `v`;
        // MADV_HUGEPAGE only changes how the kernel backs those pages (the
        // contents are kept), so no memory is read, written or freed. A
        // failure (THP disabled) leaves ordinary pages: ignored.
        unsafe {
            libc::madvise(
                aligned as *mut libc::c_void,
                end - aligned,
                libc::MADV_HUGEPAGE,
            );
        }
    }
}

#[cfg(not(target_os = "linux"))]
fn advise_huge_pages<T>(_v: &[T]) {}
