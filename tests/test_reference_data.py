"""One rule finds the reference data for the tests and the benchmarks, with nothing machine-specific."""

from __future__ import annotations

from rise_serve.model.reference_data import ENV, describe, shared_dir


def test_the_environment_first_then_beside_the_checkout_or_a_parent(tmp_path, monkeypatch):
    monkeypatch.delenv(ENV, raising=False)
    checkout = tmp_path / "work" / "clones" / "rise-serve"
    checkout.mkdir(parents=True)
    assert shared_dir(checkout) is None
    assert "not found" in describe(checkout) and ENV in describe(checkout)

    (tmp_path / "work" / "shared" / "data").mkdir(parents=True)  # beside a parent folder
    assert shared_dir(checkout) == tmp_path / "work" / "shared"
    (tmp_path / "work" / "clones" / "shared" / "data").mkdir(parents=True)  # beside the checkout: nearer
    assert shared_dir(checkout) == tmp_path / "work" / "clones" / "shared"
    (tmp_path / "work" / "clones" / "shared" / "data").rmdir()
    (tmp_path / "work" / "clones" / "shared").rmdir()

    (tmp_path / "elsewhere" / "data").mkdir(parents=True)
    monkeypatch.setenv(ENV, str(tmp_path / "elsewhere"))
    assert shared_dir(checkout) == tmp_path / "elsewhere"
    assert describe(checkout) == f"reference data: {tmp_path / 'elsewhere'} (${ENV})"
    monkeypatch.setenv(ENV, str(tmp_path / "missing"))  # a setting without data/ does not count
    assert shared_dir(checkout) == tmp_path / "work" / "shared"
