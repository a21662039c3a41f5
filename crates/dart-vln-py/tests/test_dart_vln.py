"""The Python package against the command line and the DART formulas.

Needs the benchmark data (``$DART_VLN_DATA`` or ``../shared/data`` beside the checkout) and the
``dart-vln`` binary (``$DART_VLN_BIN``, else ``target/release/dart-vln`` of the checkout, which
``cargo test --workspace --release`` builds).
"""

import json
import math
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

import dart_vln as dv

REPO = Path(__file__).resolve().parents[3]
DATA = Path(os.environ.get("DART_VLN_DATA", REPO.parent / "shared" / "data"))
SHORTEST = DATA / "trajectories" / "val_unseen_shortest_agent.json"
BIN = Path(os.environ.get("DART_VLN_BIN", REPO / "target" / "release" / "dart-vln"))


def cli(*args, check=True):
    assert BIN.is_file(), f"{BIN} is missing: build it with cargo build --release -p dart-vln"
    r = subprocess.run(
        [str(BIN), "--data", str(DATA), *args], capture_output=True, text=True, cwd=REPO
    )
    if check:
        assert r.returncode == 0, r.stderr
    return r


# --- scoring -------------------------------------------------------------------------------


def test_the_shortest_agent_scores_sr_100_as_on_the_command_line():
    ev = dv.score(SHORTEST, "r2r", "val_unseen", data=DATA)
    s = ev["summary"]
    assert s["SR"] == 100.0 and s["SPL"] == 100.0 and s["NE"] == 0.0
    assert len(ev["episodes"]) == 2349
    want = json.loads(cli("score", "--task", "r2r", "--split", "val_unseen", "--json", str(SHORTEST)).stdout)
    assert s == want


def test_a_list_of_trajectories_scores_like_the_file():
    trajs = json.loads(SHORTEST.read_text())[:50]
    ev = dv.score(trajs, "r2r", "val_unseen", data=DATA, allow_partial=True)
    assert ev["summary"]["episodes"] == 50
    by_id = {e["instr_id"]: e for e in dv.score(SHORTEST, data=DATA)["episodes"]}
    for e in ev["episodes"]:
        assert e == by_id[e["instr_id"]]
    # Standing at the start: nothing walked, and the error is the start's distance to the goal.
    t = dict(trajs[0])
    t["trajectory"] = t["trajectory"][:1]
    stay = dv.score([t], data=DATA, allow_partial=True)["episodes"][0]
    assert stay["trajectory_length"] == 0.0
    assert math.isclose(stay["nav_error"], by_id[t["instr_id"]]["reference_length"], rel_tol=1e-9)


def test_scoring_errors_name_the_item():
    with pytest.raises(dv.DartVlnError, match="nope.json"):
        dv.score(DATA / "nope.json", data=DATA)
    with pytest.raises(dv.DartVlnError, match="no_such_instr"):
        dv.score([{"instr_id": "no_such_instr", "trajectory": [["x"]]}], data=DATA, allow_partial=True)
    with pytest.raises(dv.DartVlnError, match="r3r"):
        dv.score(SHORTEST, "r3r", data=DATA)
    # The same message as the command line.
    r = cli("score", "--task", "r2r", "--split", "val_unseen", str(DATA / "nope.json"), check=False)
    assert r.returncode != 0
    with pytest.raises(dv.DartVlnError) as e:
        dv.score(DATA / "nope.json", data=DATA)
    assert r.stderr.strip() == f"error: {e.value}"


def test_paired_bootstrap_of_a_run_against_itself_and_a_worse_one():
    full = dv.score(SHORTEST, data=DATA)
    same = dv.paired_bootstrap(full, full, resamples=200)
    assert [d["metric"] for d in same] == ["SR", "SPL", "TL", "NE", "backtrack_rate"]
    assert all(d["delta"] == 0 and not d["significant"] for d in same)
    trajs = json.loads(SHORTEST.read_text())
    stay = [{"instr_id": t["instr_id"], "trajectory": t["trajectory"][:1]} for t in trajs]
    worse = dv.score(stay, data=DATA)
    d = {x["metric"]: x for x in dv.paired_bootstrap(full, worse, resamples=200, seed=1)}
    assert d["SR"]["delta"] < -90 and d["SR"]["significant"]
    assert d["SR"]["ci_low"] <= d["SR"]["delta"] <= d["SR"]["ci_high"]
    with pytest.raises(dv.DartVlnError, match="same episodes"):
        dv.paired_bootstrap(full, full["episodes"][:10])


# --- DART ----------------------------------------------------------------------------------


def test_dart_config_is_the_papers_and_refuses_unknown_keys():
    c = dv.dart_config("decay+anti-loop")
    assert (c["decay_lambda"], c["repeat_weight"], c["min_mem_weight"], c["max_mem_weight"]) == (
        0.12, 0.15, 0.35, 1.0)
    assert (c["backtrack_penalty"], c["revisit_penalty"], c["revisit_thresh"]) == (0.22, 0.06, 2)
    assert c["read_decay"] and c["anti_loop"] and not c["write_update"]
    assert dv.dart_config("baseline", decay_lambda=0.3)["decay_lambda"] == 0.3
    assert set(dv.VARIANTS) == {"baseline", "update-only", "decay-only", "full-mode", "decay+anti-loop"}
    with pytest.raises(dv.DartVlnError, match="decay_lamda"):
        dv.dart_config("decay-only", decay_lamda=0.3)
    with pytest.raises(dv.DartVlnError, match="decay-onyl"):
        dv.dart_config("decay-onyl")


def test_memory_weights_follow_the_formula():
    ages = np.array([0, 1, 3, 10, 40])
    visits = np.array([0, 1, 2, 5, 0])
    nov = np.array([1.0, 0.5, 0.0, 0.2, 1.0])
    w = dv.memory_weights(ages, visits, nov)
    lam, alpha = 0.12, 0.15
    c = np.maximum(visits, 1)  # a slot counts as visited once from its creation, as upstream
    want = np.exp(-lam * ages) * np.maximum(1 - alpha * c / (c + 1), 0.1) * (0.5 + 0.5 * nov)
    np.testing.assert_allclose(w, np.clip(want, 0.35, 1.0), rtol=1e-6)
    assert w.dtype == np.float32
    with pytest.raises(dv.DartVlnError, match="one entry per slot"):
        dv.memory_weights([1, 2], [0], [1.0, 1.0])


def test_slot_memory_appends_and_the_update_modes_merge():
    rng = np.random.default_rng(0)
    f = rng.normal(size=(3, 4)).astype(np.float32)
    pos = [[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]]
    m = dv.SlotMemory(4, dv.dart_config("decay-only"))
    assert m.observe(f, pos) == {"step": 1, "appended": 3, "merged": 0, "dropped": 0}
    # The same place again, a little moved: appended again (append-only path).
    assert m.observe(f, np.asarray(pos) + 0.1)["appended"] == 3
    assert len(m) == 6
    np.testing.assert_array_equal(m.ages, [1, 1, 1, 0, 0, 0])
    np.testing.assert_allclose(m.features[:3], f)
    w = m.decay_weights()
    np.testing.assert_allclose(w, dv.memory_weights(m.ages, m.visit_counts, m.novelty_ema), rtol=1e-6)
    np.testing.assert_allclose(m.read_log_priors(), np.log(w), rtol=1e-5)
    u = dv.SlotMemory(4, dv.dart_config("full-mode"))
    u.observe(f, pos)
    s = u.observe(f, np.asarray(pos) + 0.1)
    assert (s["appended"], s["merged"]) == (0, 3) and len(u) == 3
    np.testing.assert_array_equal(u.visit_counts, [2, 2, 2])  # created = 1, each merge + 1
    np.testing.assert_array_equal(u.ages, [0, 0, 0])
    assert dv.SlotMemory(4, dv.dart_config("baseline")).read_log_priors() is None
    with pytest.raises(dv.DartVlnError, match=r"\(P, 4\)"):
        m.observe(np.zeros((2, 3)), pos[:2])


def toy():
    """A(0,0) — B(1,0) — C(2,0) — D(3,0), and E(1,1.5) off B; the agent walked A→B→C."""
    g = dv.FloydGraph()
    g.add_edge("A", "B", 1.0)
    g.update("A")
    g.add_edge("B", "A", 1.0)
    g.add_edge("B", "C", 1.0)
    g.add_edge("B", "E", 1.5)
    g.update("B")
    g.add_edge("C", "B", 1.0)
    g.add_edge("C", "D", 1.0)
    g.update("C")
    return g


CANDS = [None, "A", "B", "C", "D", "E"]
PROBS = [0.20, 0.0, 0.0, 0.0, 0.35, 0.45]
SEL = [True, False, False, False, True, True]


def test_anti_loop_turns_away_from_the_way_back():
    g = toy()
    assert g.path("C", "E") == ["B", "E"] and g.distance("A", "D") == 3.0
    o = dv.anti_loop(PROBS, CANDS, g, "C", prev="B", visits={"A": 1, "B": 1, "C": 1}, t=2, selectable=SEL)
    assert (o["original_action"], o["action"]) == (5, 4)
    assert (o["backtrack_hits"], o["revisit_hits"]) == (1, 0) and o["triggered"]
    assert math.isclose(o["probs"][5], 0.45 - 0.22, rel_tol=1e-6)
    # B visited twice: the revisit penalty adds on the way through B.
    o2 = dv.anti_loop(PROBS, CANDS, g, "C", prev="B", visits={"B": 2}, t=2, selectable=SEL)
    assert (o2["backtrack_hits"], o2["revisit_hits"]) == (1, 1)
    assert math.isclose(o2["probs"][5], 0.45 - 0.28, rel_tol=1e-6)
    # Off before min_step, and off in variants without anti-loop.
    assert not dv.anti_loop(PROBS, CANDS, g, "C", "B", t=0, selectable=SEL)["applied"]
    base = dv.anti_loop(PROBS, CANDS, g, "C", "B", t=2, selectable=SEL, config=dv.dart_config("baseline"))
    assert base["action"] == 5 and not base["triggered"]


def test_anti_loop_takes_any_graph_with_a_path_method():
    g = toy()

    class Paths:
        def path(self, a, b):
            return g.path(a, b)

    a = dv.anti_loop(PROBS, CANDS, g, "C", "B", t=2, selectable=SEL)
    b = dv.anti_loop(PROBS, CANDS, Paths(), "C", "B", t=2, selectable=SEL)
    np.testing.assert_array_equal(a["probs"], b["probs"])
    assert {k: v for k, v in a.items() if k != "probs"} == {k: v for k, v in b.items() if k != "probs"}

    class Broken:
        def path(self, a, b):
            raise KeyError(f"no node {b}")

    with pytest.raises(KeyError, match="no node"):
        dv.anti_loop(PROBS, CANDS, Broken(), "C", "B", t=2, selectable=SEL)
    with pytest.raises(dv.DartVlnError, match="candidate list length"):
        dv.anti_loop(PROBS, CANDS[:3], g, "C", "B", t=2, selectable=SEL)


# --- the main job --------------------------------------------------------------------------


def _without_times(summary):
    s = json.loads(json.dumps(summary))
    s.pop("text_encoding_s")
    for v in s["variants"]:
        for k in ("runtime_s", "episode_seconds_sum", "ms_per_step"):
            v.pop(k)
    return s


@pytest.mark.parametrize("task", ["r2r", "reverie"])
def test_compare_returns_what_the_command_line_writes(tmp_path, task):
    variants = ["baseline", "decay+anti-loop"]
    r = dv.compare(task, "val_unseen", variants=variants, limit=12, out=tmp_path / "py",
                   resamples=300, data=DATA)
    cli("--quiet", "compare", "--task", task, "--split", "val_unseen", "--variants", ",".join(variants),
        "--limit", "12", "--resamples", "300", "--out", str(tmp_path / "cli"))
    want = json.loads((tmp_path / "cli" / "summary.json").read_text())
    assert _without_times(r["summary"]) == _without_times(want)
    assert r["summary"] == json.loads((tmp_path / "py" / "summary.json").read_text())
    assert r["tables"] == (tmp_path / "py" / "tables.md").read_text()
    assert [v["variant"] for v in r["summary"]["variants"]] == variants
    for v in variants:
        rows = r["per_episode"][v]
        assert len(rows["instr_id"]) == 12 and isinstance(rows["spl"], np.ndarray)
        assert math.isclose(100 * rows["success"].mean(), next(
            x["summary"]["SR"] for x in r["summary"]["variants"] if x["variant"] == v), abs_tol=1e-9)
        traj_py = json.loads((tmp_path / "py" / f"{v}.json").read_text())
        traj_cli = json.loads((tmp_path / "cli" / f"{v}.json").read_text())
        assert traj_py == traj_cli


def test_compare_flags_are_checked_by_the_command_parser(tmp_path):
    with pytest.raises(dv.DartVlnError, match="decay-lambda"):
        dv.compare(limit=1, out=tmp_path, decay_lambda="fast", data=DATA)
    with pytest.raises(dv.DartVlnError, match="no-such-variant"):
        dv.compare(variants=["no-such-variant"], limit=1, out=tmp_path, data=DATA)


def test_the_readme_session_prints_what_it_says(capsys, monkeypatch):
    """The README's Python session runs as written (from the checkout's root) and prints the
    values its comments give."""
    text = (REPO / "README.md").read_text()
    start = text.index("```python\nimport dart_vln as dv\n") + len("```python\n")
    code = text[start:text.index("```", start)]
    monkeypatch.chdir(REPO)
    monkeypatch.setenv("DART_VLN_DATA", str(DATA))
    exec(compile(code, "README.md", "exec"), {})
    printed = capsys.readouterr().out.splitlines()
    want = [line.split("#")[-1].strip() for line in code.splitlines() if line.startswith("print(")]
    assert [" ".join(p.split()) for p in printed] == [" ".join(w.split()) for w in want]
