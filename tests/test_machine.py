"""The machine line that timings and scores carry names the CPU generation, not only its vendor."""

from efficientfuser.machine import cpu_name, cpuinfo_fields

ZEN3 = """processor\t: 0
vendor_id\t: AuthenticAMD
cpu family\t: 25
model\t\t: 1
model name\t: AMD EPYC
flags\t\t: fpu sse2 avx avx2 fma

processor\t: 1
model name\t: another
"""
ZEN5 = (
    ZEN3.replace(": 25", ": 26")
    .replace(": 1\nmodel name", ": 2\nmodel name")
    .replace("avx2 fma", "avx2 fma avx512f avx512bw avx512_vnni avx512_bf16")
)


def test_two_cpus_with_the_same_model_name_get_different_lines():
    assert cpu_name(cpuinfo_fields(ZEN3)) == "AMD EPYC (family 25 model 1, AVX2)"
    assert cpu_name(cpuinfo_fields(ZEN5)) == "AMD EPYC (family 26 model 2, AVX-512, VNNI, BF16)"


def test_only_the_first_processor_is_read_and_a_bare_name_stays_bare():
    assert cpuinfo_fields(ZEN3)["model name"] == "AMD EPYC"
    assert cpu_name({"model name": "Some CPU"}) == "Some CPU"
