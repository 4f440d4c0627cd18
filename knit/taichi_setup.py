"""What knitsim changes in Taichi before `ti.init` (taichi 1.7.4, pinned).

Short debug info. Taichi turns every kernel instantiation's Python AST into
its IR in Python, and gives every statement a debug-info string: the file and
line, then the source line re-wrapped with `textwrap` and a caret line under
the expression, for error messages. A kernel is instantiated once per distinct
set of template fields (each simulation owns its fields: `bench --suite
accuracy` builds 15, so about 900 instantiations), and that string is built
for every node of every one, whether an error ever comes or not. Profiled
(cProfile, `bench --suite accuracy --quick`): 25 of 133 s in
`get_pos_info` (1.5 M `textwrap.wrap` calls); timed without the profiler,
the suite took 87 s with the short form against 97 s without it (2 cores).
The short form keeps what locates an error, the file, line and function;
KNITSIM_TAICHI_DEBUG_INFO=full keeps Taichi's own.
"""
import contextlib
import os
import sys

TAICHI_VERSION = (1, 7, 4)


def short_debug_info() -> bool:
    """Replace Taichi's per-statement debug string by its first line (file,
    line, function); True if done (only on the pinned version, and unless
    KNITSIM_TAICHI_DEBUG_INFO=full)."""
    if os.environ.get("KNITSIM_TAICHI_DEBUG_INFO") == "full":
        return False
    import taichi as ti
    from taichi.lang.ast import ast_transformer_utils as utils
    ctx = getattr(utils, "ASTTransformerContext", None)
    if tuple(ti.__version__) != TAICHI_VERSION or not hasattr(ctx, "get_pos_info"):
        return False

    def pos_info(self, node):
        return (f'File "{self.file}", line {node.lineno + self.lineno_offset}, '
                f"in {self.func.func.__name__}:\n")

    ctx.get_pos_info = pos_info
    return True


@contextlib.contextmanager
def quiet_stdout():
    """Drop what Taichi prints to stdout (its banner, 'Starting on arch') at the
    file-descriptor level, so stdout carries only our output. Python's
    sys.stdout object is left alone (replacing it makes Taichi wrap it)."""
    sys.stdout.flush()
    saved, devnull = os.dup(1), os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)
