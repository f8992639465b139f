"""The machine line every timing carries (results/timings.json, bench JSON): the same 2-core
budget differs ~2.2x between CPUs with and without bf16 matmul, so the line must say which."""

from __future__ import annotations

from gefu_sim import machine

AMX = "processor\t: 0\nmodel name\t: Intel(R) Xeon(R) Platinum 8480+\nflags\t\t: fpu avx512f amx_bf16 amx_tile\n"
AVX2 = "processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu avx2 fma\n"


def test_machine_line_names_the_cpu_and_whether_models_train_in_bf16(monkeypatch):
    monkeypatch.setattr(machine.os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    monkeypatch.setattr(machine, "_cpuinfo", lambda: AMX)
    assert machine.cpu_has_bf16_matmul()
    line = machine.machine_line()
    assert "Intel(R) Xeon(R) Platinum 8480+" in line and "2 cores" in line and "bf16 matmul (AMX" in line
    monkeypatch.setattr(machine, "_cpuinfo", lambda: AVX2)
    assert not machine.cpu_has_bf16_matmul()
    assert "AMD EPYC" in machine.machine_line() and "no bf16 matmul (models train in fp32)" in machine.machine_line()
    monkeypatch.setattr(machine, "_cpuinfo", lambda: "")  # no /proc/cpuinfo: the architecture, no crash
    assert machine.cpu_model() and not machine.cpu_has_bf16_matmul()


def test_the_benchmarks_record_the_facts_the_machine_line_states(monkeypatch):
    from gefu_sim.bench.common import machine as bench_machine

    monkeypatch.setattr(machine, "_cpuinfo", lambda: AVX2)
    facts = bench_machine()
    assert {k: facts[k] for k in machine.machine_facts()} == machine.machine_facts()
    assert facts["cpu"] == "AMD EPYC" and facts["bf16_matmul"] is False and facts["cores"] == machine.usable_cores()
    line = machine.machine_line()
    assert all(str(facts[k]) in line for k in ("arch", "cpu", "cores", "python"))
