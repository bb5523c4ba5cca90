"""njf keeps freed tensor memory in the process (njf_model.allocator)."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

# Page faults of a render-like chain of layers on 25 MB activations, over its last four of eight
# passes: by then the heap has grown to what the chain needs at its peak.
CHAIN = """
import resource, sys, torch
torch.set_num_threads(1)
if sys.argv[1] == "keep":
    from njf_model.allocator import keep_freed_memory
    assert keep_freed_memory()
torch.manual_seed(0)
layers = [torch.nn.Linear(96, 96) for _ in range(4)]
x = torch.randn(1024 * 64, 96)
faults = []
with torch.no_grad():
    for _ in range(8):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        h = x
        for layer in layers:
            h = torch.relu(layer(h)) + h
        del h
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(sum(faults[4:]))
"""


def _faults_once_warm(mode: str) -> int:
    done = subprocess.run([sys.executable, "-c", CHAIN, mode], capture_output=True, text=True, check=True)
    return int(done.stdout.strip())


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the thresholds are glibc's")
def test_freed_activations_are_reused_instead_of_faulted_in_again() -> None:
    plain, kept = _faults_once_warm("plain"), _faults_once_warm("keep")
    pages_of_one_layer = 1024 * 64 * 96 * 4 // 4096
    # glibc alone gives the pages back and faults them in again: usually about eight layers' worth
    # of pages here (49,024), but one CI run beside an evaluation counted an eighth of that (6,144:
    # how many faults a page-in takes depends on the kernel's state), so the premise asks only for a
    # tenth of one layer
    assert plain > pages_of_one_layer // 10
    assert kept < pages_of_one_layer // 10 and kept * 10 < plain


def test_the_njf_command_sets_it(monkeypatch) -> None:
    import njf_cli.main as main

    called = []
    monkeypatch.setattr(main, "keep_freed_memory", lambda: called.append(True))
    with pytest.raises(SystemExit):
        main.main(["--version"])
    assert called == [True]
