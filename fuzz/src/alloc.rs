//! A global allocator for fuzz binaries: while a target runs on an input, one allocation over
//! [`LIMIT`] is refused, after the input is saved where the driver said. No parser needs that
//! much for an input of the fuzzer's size, so such a request means that the input decides how
//! much is allocated (a length or count read from it and trusted). Refusing turns it into an
//! abort ("memory allocation of N bytes failed") instead of swapping the machine, or into an
//! error the driver reports when the code handles the refusal.
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::io::Write;
use std::path::Path;

/// The largest single allocation a target may make while it runs on one input.
pub const LIMIT: usize = 256 << 20;

/// The system allocator, with the limit applied on threads that [`watch`] an input.
pub struct LimitedAlloc;

#[derive(Clone, Copy)]
struct Watch {
    input: *const [u8],
    save_to: *const Path,
}

thread_local! {
    // Constant-initialised and without destructors: reading them allocates nothing, as
    // code inside an allocator must.
    static WATCH: Cell<Option<Watch>> = const { Cell::new(None) };
    static REFUSED: Cell<usize> = const { Cell::new(0) };
}

/// Applies the limit on this thread until [`unwatch`]; a refused allocation first writes
/// `input` to `save_to`. Both must stay alive and unmoved until [`unwatch`].
pub(crate) fn watch(input: &[u8], save_to: &Path) {
    let w = Watch {
        input: input as *const [u8],
        save_to: save_to as *const Path,
    };
    REFUSED.with(|r| r.set(0));
    WATCH.with(|c| c.set(Some(w)));
}

/// Stops applying the limit; the size of the allocation refused meanwhile, if any.
pub(crate) fn unwatch() -> Option<usize> {
    WATCH.with(|c| c.set(None));
    Some(REFUSED.with(Cell::get)).filter(|&n| n > 0)
}

fn refuse(size: usize) -> bool {
    if size <= LIMIT {
        return false;
    }
    let Ok(Some(w)) = WATCH.try_with(Cell::get) else {
        return false;
    };
    // Stop watching first: saving allocates (a little).
    WATCH.with(|c| c.set(None));
    REFUSED.with(|r| r.set(size));
    // SAFETY: `watch`'s caller keeps both alive until `unwatch`, and we are inside the run.
    let (input, path) = unsafe { (&*w.input, &*w.save_to) };
    if let Some(dir) = path.parent() {
        let _ = std::fs::create_dir_all(dir);
    }
    let _ = std::fs::write(path, input);
    // The refusal usually ends the process (Rust aborts when an allocation fails), so this
    // is the one place left to say where the input went.
    let _ = writeln!(
        std::io::stderr(),
        "vlloc-fuzz: a target asked for {size} bytes in one allocation (the limit is {} MiB); \
         the input is saved at {}",
        LIMIT >> 20,
        path.display()
    );
    true
}

// SAFETY: every request is passed to `System` unchanged or refused with a null pointer,
// which `GlobalAlloc` allows.
unsafe impl GlobalAlloc for LimitedAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if refuse(layout.size()) {
            return std::ptr::null_mut();
        }
        // SAFETY: as the caller promised us.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if refuse(layout.size()) {
            return std::ptr::null_mut();
        }
        // SAFETY: as the caller promised us.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if refuse(new_size) {
            return std::ptr::null_mut();
        }
        // SAFETY: as the caller promised us.
        unsafe { System.realloc(ptr, layout, new_size) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: as the caller promised us.
        unsafe { System.dealloc(ptr, layout) }
    }
}
