"""The one options idiom (colmap_sdr.core.options): from_dict names bad keys and checks types,
enum fields take their value strings, and every options tree is plain data."""

from __future__ import annotations

import dataclasses
import json
import pickle
from dataclasses import dataclass, field
from typing import Literal

import pytest

from colmap_sdr import OutlierRule, ReconstructOptions
from colmap_sdr.core.options import Options, check_choice, check_number, from_dict


@dataclass(kw_only=True)
class Inner(Options):
    count: int = 1
    rate_hz: float = 2.0
    rule: OutlierRule = "mean_std"


@dataclass(kw_only=True)
class Outer(Options):
    name: str = "a"
    mode: Literal["fast", "exact"] = "fast"
    limit: int | None = None
    flag: bool = False
    inner: Inner = field(default_factory=Inner)
    overrides: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_number(self, "limit", low=1, integer=True, optional=True)


def test_nested_values_and_literals_are_read():
    options = Outer.from_dict(
        {"mode": "exact", "limit": 3, "inner": {"rate_hz": 5, "rule": "fraction"}, "overrides": {"x": 1}}
    )
    assert options.mode == "exact" and options.limit == 3
    assert options.inner.rule == "fraction"
    # an integer where a float is expected is widened, as TOML writers expect
    assert options.inner.rate_hz == 5.0 and isinstance(options.inner.rate_hz, float)
    assert options.overrides == {"x": 1}
    assert Outer.from_dict({}) == Outer()


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"inner": {"cuont": 2}}, "unknown option inner.cuont"),
        ({"inner": {"count": "2"}}, r"inner.count='2' but expected an integer"),
        ({"inner": {"count": True}}, r"inner.count=True but expected an integer"),
        ({"inner": {"rule": "median"}}, r"inner.rule='median' but expected one of 'mean_std'"),
        ({"mode": "slow"}, r"mode='slow' but expected one of 'fast', 'exact'"),
        ({"flag": 1}, r"flag=1 but expected true or false"),
        ({"limit": 2.5}, r"limit=2.5 but expected an integer or none"),
        ({"limit": 0}, r"limit=0 but expected None or an integer >= 1"),
        ({"inner": 3}, r"\[inner\] must be a table"),
        ({"name": ["a"]}, r"name=\['a'\] but expected a string"),
    ],
)
def test_bad_keys_and_types_are_named(values, message):
    with pytest.raises(ValueError, match=message):
        from_dict(Outer, values)


def test_check_choice_words_its_error():
    with pytest.raises(ValueError, match=r"mode='x' but expected one of 'fast', 'exact'"):
        check_choice({"mode": "x"}, "mode", ("fast", "exact"))


def test_a_literal_field_is_checked_from_its_annotation():
    @dataclass(kw_only=True)
    class Choosy(Options):
        mode: Literal["fast", "exact"] = "fast"
        maybe: Literal["a", "b"] | None = None

    assert Choosy(mode="exact", maybe=None).mode == "exact"
    with pytest.raises(ValueError, match=r"mode='slow' but expected one of 'fast', 'exact'"):
        Choosy(mode="slow")
    with pytest.raises(ValueError, match=r"maybe='c' but expected one of 'a', 'b'"):
        Choosy(maybe="c")


def test_every_fixed_choice_option_is_a_literal():
    # One way to write a fixed choice: a Literal annotation, which the base class checks. No
    # options dataclass keeps an enum or repeats its choices in __post_init__.
    import enum
    import typing

    from colmap_sdr.core.options import choices

    def walk(cls):
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            hint = hints[f.name]
            if dataclasses.is_dataclass(hint):
                yield from walk(hint)
            else:
                yield cls, f.name, hint

    for cls, name, hint in walk(ReconstructOptions):
        args = typing.get_args(hint) or (hint,)
        assert not any(isinstance(a, type) and issubclass(a, enum.Enum) for a in args), (cls, name)
        if choices(hint):
            assert all(isinstance(c, str) for c in choices(hint)), (cls, name)


def test_the_bundle_adjustment_losses_are_pycolmaps():
    import typing

    import pycolmap

    from colmap_sdr.colmap.settings import RefinementOptions
    from colmap_sdr.core.options import choices

    hint = typing.get_type_hints(RefinementOptions)["ba_loss_function"]
    assert sorted(c.upper() for c in choices(hint)) == sorted(pycolmap.LossFunctionType.__members__)


def test_every_options_tree_is_plain_data():
    # The whole reconstruct options tree: no runtime object (clients, callbacks) hides in it,
    # so the report can serialise it and a TOML file can say everything it holds.
    options = ReconstructOptions()
    values = options.to_dict()
    json.dumps(values)
    assert ReconstructOptions.from_dict(values) == options
    assert dataclasses.asdict(options)
    assert pickle.loads(pickle.dumps(options)) == options
    assert values["mapper"]["lines"]["solver"] == "irls"


def test_bundle_adjustment_solver_switch_reaches_ceres():
    """ba_max_direct_sparse_images is the image count up to which pycolmap's bundle adjuster
    keeps the sparse direct Schur solver; it must be a positive integer."""
    from colmap_sdr.colmap.adjustment import bundle_adjustment_options
    from helpers import mapper_options

    settings = mapper_options(ba_max_direct_sparse_images=2500).refine_settings()
    ba = bundle_adjustment_options(settings)
    assert ba.ceres.max_num_images_direct_sparse_cpu_solver == 2500
    assert ba.ceres.auto_select_solver_type
    with pytest.raises(ValueError, match="ba_max_direct_sparse_images"):
        mapper_options(ba_max_direct_sparse_images=0)


# --- integers pycolmap takes as a C int, and tables given as values (issue 27) -------------

def _integer_fields(cls, prefix=""):
    """Dotted paths of the integer fields (int or int | None) in the options tree of ``cls``."""
    import typing

    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            yield from _integer_fields(hint, f"{prefix}{f.name}.")
        elif hint is int or int in typing.get_args(hint):
            yield f"{prefix}{f.name}"


def _nested(path: str, value) -> dict:
    head, _, rest = path.partition(".")
    return {head: _nested(rest, value) if rest else value}


@pytest.mark.parametrize("path", sorted(_integer_fields(ReconstructOptions)))
def test_every_integer_option_is_bounded_by_a_c_int(path):
    # 2**31 is the first integer pycolmap's C int fields refuse (mid-run, in pybind11).
    with pytest.raises(ValueError, match=rf"^{path}=2147483648 but expected an integer"):
        ReconstructOptions.from_dict(_nested(path, 2**31))


@pytest.mark.parametrize("path", ["mapper.refinement.ba_max_num_iterations",
                                  "extraction.max_num_features", "matching.sequential_overlap"])
def test_a_huge_integer_in_a_configuration_is_refused_with_its_key(tmp_path, path):
    from colmap_sdr.pipeline.presets import build_options

    table, _, key = path.rpartition(".")
    config = tmp_path / "huge.toml"
    config.write_text(f"[{table}]\n{key} = 9999999999999999\n")
    with pytest.raises(ValueError, match=rf"{path}=9999999999999999 but expected an integer "
                                         r".*2147483647"):
        build_options(config=config)


def test_integer_ranges_are_written_as_integers():
    from colmap_sdr.core.options import check_random_seed

    with pytest.raises(ValueError, match=r"random_seed=2147483648 but expected an integer in "
                                         r"\[-1, 2147483647\]"):
        check_random_seed(2**31)


@pytest.mark.parametrize(
    ("text", "key"),
    [("mapper = 5\n", "mapper"), ("[mapper]\nrefinement = 3\n", "mapper.refinement"),
     ("extraction = \"fast\"\n", "extraction")],
)
def test_a_value_where_a_table_belongs_is_refused_with_its_key(tmp_path, text, key):
    # Merged with a preset or flags that set the same table, the value used to be replaced by
    # their table, and the file's intent dropped without a word.
    from colmap_sdr.pipeline.presets import build_mapper_options, build_options

    config = tmp_path / "scalar.toml"
    config.write_text(text)
    message = rf"\[{key}\] must be a table, got "
    with pytest.raises(ValueError, match=message):
        build_options("small", config, {"mapper": {"refinement": {"ba_refinements": 2},
                                                   "random_seed": 1},
                                        "extraction": {"num_threads": 1}})
    with pytest.raises(ValueError, match=message):
        build_options("default", config)
    if key.startswith("mapper"):
        with pytest.raises(ValueError, match=message):
            build_mapper_options("large", config, {"random_seed": 1})


@pytest.mark.parametrize("threads", [-5, 0])
def test_the_mappers_thread_count_is_checked_when_read(threads):
    from colmap_sdr import MapperOptions

    with pytest.raises(ValueError, match=f"num_threads={threads} but expected"):
        MapperOptions.from_dict({"num_threads": threads})
