"""The pipeline's seams: the stages reconstruct composes, the normals policy, errors with fields, the header reader."""

from __future__ import annotations

import io
import pickle

import numpy as np
import pytest
from helpers import sphere_cloud, vertex_array, write_ply_file

from hybrid_mesher import core
from hybrid_mesher.config import Settings
from hybrid_mesher.errors import ConfigError, InputError, OutputError, OutputIsInputError, ReconstructionError
from hybrid_mesher.files import check_output_path
from hybrid_mesher.io.chunked import PlyVertexSource
from hybrid_mesher.io.ply_header import read_header
from hybrid_mesher.io.ply_reader import read_cloud
from hybrid_mesher.normals_policy import NormalsPolicy, resolve_normals


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


# --------------------------------------------------------------------------- stages


def test_reconstruct_is_prepare_then_mesh_points():
    points, normals = sphere_cloud(600)
    settings = Settings()
    whole = core.reconstruct(points, normals, settings=settings)
    prepared = core.prepare_points(points, normals)
    staged = core.mesh_points(prepared, settings, NormalsPolicy.from_settings(settings))
    assert len(whole.faces) > len(points)  # (a real mesh, not an empty pair of results)
    np.testing.assert_array_equal(whole.faces, staged.faces)
    np.testing.assert_array_equal(whole.normals, staged.normals)


def test_prepared_points_map_back_to_input_rows():
    points, normals = sphere_cloud(200)
    doubled = np.vstack([points, points[:10], [[np.nan, 0.0, 0.0]]])
    prepared = core.prepare_points(doubled)
    assert len(prepared.points) == len(points) and prepared.n_input == len(doubled)
    np.testing.assert_array_equal(prepared.rows, np.arange(len(points)))
    faces = np.array([[0, 1, 2]])
    np.testing.assert_array_equal(prepared.input_faces(faces), faces)
    out = prepared.input_normals(normals)
    assert out.shape == (len(doubled), 3) and np.isnan(out[len(points):]).all()
    # input faces on a row not meshed (a repeat) are left out
    np.testing.assert_array_equal(prepared.local_faces(np.array([[0, 1, 2], [0, 1, len(points)]])), [[0, 1, 2]])


def test_choose_diameters_takes_the_given_one():
    points, _ = sphere_cloud(300)
    assert core.choose_diameters(points, Settings(diameter=0.1, max_diameter=0.2)) == pytest.approx([0.1, 0.15, 0.2])


# --------------------------------------------------------------------------- normals policy


def test_as_given_policy_keeps_the_normals_whatever_the_settings_say():
    points, normals = sphere_cloud(300)
    settings = Settings(normals="estimate", orient="up", height_field=None)
    policy = NormalsPolicy.as_given(settings)
    resolved = resolve_normals(points, -normals.copy(), policy)
    assert (resolved.source, resolved.orientation) == ("input", "input")
    np.testing.assert_allclose(resolved.normals, -normals)
    assert NormalsPolicy.from_settings(settings).mode == "estimate"


def test_policy_refuses_missing_or_unusable_input_normals():
    policy = NormalsPolicy(mode="input")
    with pytest.raises(InputError) as e:
        policy.uses_input(False)
    assert str(e.value) == "normals input was given but the input has no normals (nx, ny, nz)"
    assert e.value.said_with(_flag) == "--normals input was given but the input has no normals (nx, ny, nz)"
    with pytest.raises(InputError) as e:
        policy.input_usable(3, "a.ply")
    assert e.value.path == "a.ply"
    assert e.value.said_with(_flag) == "a.ply: --normals input was given but 3 input normals are zero or not finite"
    assert NormalsPolicy().input_usable(3, "a.ply") is False
    assert NormalsPolicy().input_usable(0, "a.ply") is True
    assert NormalsPolicy(mode="estimate").uses_input(True) is False


# --------------------------------------------------------------------------- errors


def test_errors_carry_their_fields_and_keep_them_through_pickling():
    e = InputError.of("scan.ply", "no vertex element", element="vertex")
    assert (str(e), e.path, e.problem, e.element) == ("scan.ply: no vertex element", "scan.ply", "no vertex element",
                                                      "vertex")
    again = pickle.loads(pickle.dumps(ConfigError.naming("$max_hole must be 0 or more, got -1")))
    assert str(again) == "max_hole must be 0 or more, got -1"
    assert again.said_with(_flag) == "--max-hole must be 0 or more, got -1"
    said = InputError("too few usable points: 2 (at least 3 are needed)").at("c.ply")
    assert str(said) == "c.ply: too few usable points: 2 (at least 3 are needed)" and said.path == "c.ply"
    assert said.at("other.ply") is said  # an error that names its file keeps it


def test_no_triangle_error_names_the_diameter_option():
    e = core.no_triangle_error("c.ply", [0.5, 1.0])
    assert isinstance(e, ReconstructionError)
    assert e.said_with(_flag) == "c.ply: no triangle could be made with ball diameters 0.5 to 1 (see --diameter)"
    assert str(e) == "c.ply: no triangle could be made with ball diameters 0.5 to 1 (see diameter)"


def test_the_output_being_the_input_is_its_own_error(tmp_path):
    src = write_ply_file(tmp_path / "in.ply", vertex_array(sphere_cloud(10)[0]))
    with pytest.raises(OutputIsInputError) as e:
        check_output_path(src, src)
    assert isinstance(e.value, OutputError) and e.value.path == str(src)


# --------------------------------------------------------------------------- header reader

HEADER = b"ply\nformat ascii 1.0\ncomment made here\nelement vertex 3\nproperty float x\nproperty float y\n" \
         b"property float z\nend_header\n"
ROWS = b"0 0 0\n1 0 0\n0 1 0\n"


@pytest.mark.parametrize("newline", [b"\n", b"\r\n", b"\r"], ids=["LF", "CRLF", "CR"])
def test_header_lines_end_as_the_first_line_does(newline):
    data = HEADER.replace(b"\n", newline)
    stream = io.BytesIO(data + ROWS)
    header = read_header("c.ply", stream)
    assert header.format == "ascii" and header.text and header.byte_order == "="
    assert [e.name for e in header.elements] == ["vertex"] and header["vertex"].count == 3
    assert [p.name for p in header["vertex"].properties] == ["x", "y", "z"]
    assert header.comments == ["made here"]
    assert stream.tell() == header.data_offset == len(data)


@pytest.mark.parametrize("header, problem", [
    (HEADER.replace(b"vertex 3", b"vertex three"), "malformed header: line 4: expected integer count"),
    (HEADER.replace(b"ascii", b"binary"), "malformed header: line 2: don't understand format 'binary'"),
    (HEADER.replace(b"1.0", b"2.0"), "malformed header: line 2: expected version '1.0'"),
    (HEADER.replace(b"end_header\n", b""),
     "malformed header: line 8: expected one of {element, comment, property, end_header}"),
    (HEADER.replace(b"comment made here\n", b"\n"), "malformed header: line 3: early end-of-file"),
    (HEADER.replace(b"property float y", b"property float x"), "malformed header: two properties with same name"),
    (HEADER.replace(b"end_header", b"element vertex 1\nend_header"), "malformed header: two elements with same name"),
    (HEADER.replace(b"format", b"element vertex 3\nformat"),
     "malformed header: line 2: expected one of {format, comment, obj_info}"),
    (HEADER.replace(b"property float z", b"property list uchar z"),
     "malformed header: line 7: expected \"property list {len_type} {val_type} {name}\""),
    (HEADER.replace(b"made here", b"caf\xe9"), "malformed header: non-ASCII characters"),
    (b"plx\n" + HEADER[4:], "not a PLY file"),
])
def test_both_readers_refuse_a_bad_header_in_the_same_words(tmp_path, header, problem):
    src = tmp_path / "c.ply"
    src.write_bytes(header + ROWS)
    for read in (read_cloud, PlyVertexSource):
        with pytest.raises(InputError) as e:
            read(src)
        assert str(e.value) == f"{src}: {problem}", read
        assert e.value.path == str(src) and e.value.problem == problem


# --------------------------------------------------------------------------- strategies


def test_the_strategy_follows_the_inputs_and_options(tmp_path):
    from hybrid_mesher.strategies import Strategy, choose_strategy, mesh

    src = write_ply_file(tmp_path / "in.ply", vertex_array(*sphere_cloud(400)))
    other = write_ply_file(tmp_path / "other.ply", vertex_array(*sphere_cloud(400, center=(0.0, 0.0, 0.5))))
    assert choose_strategy([src]) == Strategy.IN_CORE
    assert choose_strategy([src], n_slices=2) == Strategy.SLICED
    assert choose_strategy([src], memory_limit=10**12) == Strategy.SLICED
    assert choose_strategy([src, other]) == Strategy.SCAN_SET
    with pytest.raises(ConfigError):
        choose_strategy([src, other], n_slices=2)
    stats, strategy = mesh([src], tmp_path / "out.ply")
    assert strategy == Strategy.IN_CORE and stats.triangles > 0 and (tmp_path / "out.ply").is_file()
