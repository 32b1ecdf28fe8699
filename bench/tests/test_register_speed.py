"""bench.register_speed: a CPU smoke run writes its section through bench.report, and a second run
of the same configuration replaces it."""

from bench import register_speed

TINY = ["--device", "cpu", "--size", "16", "--shape", "16", "--batch", "2", "--iters", "3", "--host-iters", "3",
        "--calls", "2", "--rounds", "1"]


def test_a_smoke_run_writes_one_section_per_configuration(tmp_path):
    out = tmp_path / "register_speed.md"
    assert register_speed.main([*TINY, "--out", str(out)]) == 0
    first = out.read_text()
    assert first.startswith(f"# {register_speed.TITLE}\n")
    assert "## CPU, 16 x 16, batch 2\n<!-- configuration: register_speed batch=2 device=cpu host_iters=3 iters=3 shape=16 size=16 -->" in first
    for measure in ("graph_loss", "register, every case running", "register, paper's stopping rule", "register, host loop"):
        assert f"| {measure} | " in first
    assert register_speed.main([*TINY, "--out", str(out)]) == 0
    assert out.read_text().count("## CPU, 16 x 16, batch 2") == 1
