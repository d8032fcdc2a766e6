"""The machine record that run.json and the compare raw files carry."""

from __future__ import annotations

from pathlib import Path

import pytest

from policy_store.machine import cpu_simd, machine_info


@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        ("fpu sse4_2 avx avx2 avx512f avx512bw", "avx512f"),
        ("fpu sse4_2 avx avx2 fma", "avx2"),
        ("fpu sse2", "unknown"),
    ],
)
def test_the_widest_simd_extension_is_named(tmp_path: Path, flags: str, expected: str) -> None:
    info = tmp_path / "cpuinfo"
    block = f"model name\t: Test CPU\nflags\t\t: {flags}\n"
    info.write_text(f"processor\t: 0\n{block}\nprocessor\t: 1\n{block}")
    assert cpu_simd(str(info)) == expected


def test_an_unreadable_cpuinfo_gives_unknown(tmp_path: Path) -> None:
    assert cpu_simd(str(tmp_path / "absent")) == "unknown"


def test_the_record_names_cpu_and_cores() -> None:
    m = machine_info()
    assert m["cpu"] and m["cores"] >= 1
    assert set(m) == {"cpu", "simd", "cores", "machine", "python", "node"}
