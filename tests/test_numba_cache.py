"""sbip.runtime.numba_cache: an edit of any kernel module drops every cached kernel (numba
checks a cached kernel against its own file only, and a caller's machine code holds its
callees'). On copies: a module edited, then loaded again unchanged."""

from sbip.runtime.numba_cache import drop_stale_cache, sources_digest

STAMP = "pkg.sources"


def test_an_edit_of_any_kernel_module_drops_every_cached_kernel(tmp_path):
    sources, cache = tmp_path / "kernels", tmp_path / "cache"
    sources.mkdir()
    cache.mkdir()
    modules = [sources / "callee.py", sources / "caller.py"]
    modules[0].write_text("x = 1\n")
    modules[1].write_text("y = 2\n")
    for name in ("caller.f-3.py311.nbi", "caller.f-3.py311.1.nbc", "callee.cpython-311.pyc"):
        (cache / name).write_bytes(b"")
    assert drop_stale_cache(modules, cache, STAMP)  # no digest yet: dropped
    assert sorted(p.name for p in cache.iterdir()) == ["callee.cpython-311.pyc", STAMP]
    assert (cache / STAMP).read_text() == sources_digest(modules)
    (cache / "caller.f-3.py311.nbi").write_bytes(b"")  # compiled again
    assert not drop_stale_cache(modules, cache, STAMP)  # unchanged sources: kept
    assert (cache / "caller.f-3.py311.nbi").exists()
    modules[0].write_text("x = 3\n")  # the edit, in the callee's file only
    assert drop_stale_cache(modules, cache, STAMP)
    assert not (cache / "caller.f-3.py311.nbi").exists()


def test_the_digest_covers_names_and_contents_not_the_order_given(tmp_path):
    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text("1")
    b.write_text("2")
    assert sources_digest([a, b]) == sources_digest([b, a])
    renamed = tmp_path / "c.py"
    renamed.write_text("2")
    assert sources_digest([a, renamed]) != sources_digest([a, b])
    before = sources_digest([a, b])
    b.write_text("3")
    assert sources_digest([a, b]) != before


def test_an_unwritable_cache_is_left_as_it_is(tmp_path):
    module = tmp_path / "k.py"
    module.write_text("z = 0\n")
    missing = tmp_path / "no_such_cache"  # nothing to delete, nowhere to stamp
    assert drop_stale_cache([module], missing, STAMP)
    assert not missing.exists()
