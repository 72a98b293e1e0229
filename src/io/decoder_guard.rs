//! Third-party decoders that panic on hostile input (zune-jpeg's IDCT and MCU
//! code, found by fuzzing; candle's pickle reader): each call runs under
//! `catch_unwind`, with the panic message kept off stderr, and a panic becomes
//! an ordinary error naming the file. Aborts (stack overflow, allocation
//! failure) cannot be caught: the readers' size checks and the pickle scan
//! prevent those before the decoder runs.

use std::cell::Cell;
use std::sync::Once;

thread_local! {
    static GUARDED: Cell<bool> = const { Cell::new(false) };
}

static HOOK: Once = Once::new();

/// Runs `f`; a panic inside it returns None (and prints nothing).
pub fn catch<T>(f: impl FnOnce() -> T) -> Option<T> {
    HOOK.call_once(|| {
        let default = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !GUARDED.with(Cell::get) {
                default(info);
            }
        }));
    });
    let was = GUARDED.with(|g| g.replace(true));
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    GUARDED.with(|g| g.set(was));
    result.ok()
}
