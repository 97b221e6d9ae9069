"""Readers for CSV with a header, headerless columns, Raw: lines, comments."""

import numpy as np
import pytest

from bayescal.errors import InputError
from bayescal.readings.formats import iter_readings, read_readings


def _write(tmp_path, text, name="s.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_csv_with_header_time_and_comments(tmp_path):
    p = _write(tmp_path, "# a session\nt,ax,ay,az\n0.0,1,2,3\n# pause\n0.1,4,5,6\n\n0.2,7,8,9.5\n")
    r = read_readings(p)
    np.testing.assert_array_equal(r.data("accel"), [[1, 2, 3], [4, 5, 6], [7, 8, 9.5]])
    np.testing.assert_array_equal(r.time, [0.0, 0.1, 0.2])
    assert r.guess_sensor() == "accel"
    assert list(r.lines) == [3, 5, 7]


def test_paired_columns_and_unit_suffixes(tmp_path):
    p = _write(tmp_path, "t_s,ax [g],ay [g],az [g],mx_uT,my_uT,mz_uT\n0,1,2,3,4,5,6\n1,7,8,9,10,11,12\n")
    r = read_readings(p)
    np.testing.assert_array_equal(r.data("mag"), [[4, 5, 6], [10, 11, 12]])
    np.testing.assert_array_equal(r.data("accel"), [[1, 2, 3], [7, 8, 9]])
    with pytest.raises(InputError, match="--sensor"):
        r.data(None)


def test_preamble_before_header(tmp_path):
    p = _write(tmp_path, "Fs,50.00\nInitialization time,60\nmx,my,mz\n1,2,3\n4,5,6\n")
    r = read_readings(p)
    assert r.preamble == ["Fs,50.00", "Initialization time,60"]
    assert r.data("mag").shape == (2, 3)


@pytest.mark.parametrize("sep", [" ", "\t", ",", "  "])
def test_headerless_numeric_columns(tmp_path, sep):
    rows = [[1.5, -2, 3e2], [4, 5, 6]]
    p = _write(tmp_path, "\n".join(sep.join(str(v) for v in row) for row in rows) + "\n")
    np.testing.assert_array_equal(read_readings(p).data(), rows)


def test_columns_option_by_index_and_name(tmp_path):
    p = _write(tmp_path, "0 9 1 2 3\n1 9 4 5 6\n")
    with pytest.raises(InputError, match="--columns"):
        read_readings(p)
    np.testing.assert_array_equal(read_readings(p, columns="2,3,4").data(), [[1, 2, 3], [4, 5, 6]])
    with pytest.raises(InputError, match="only 5 columns"):
        read_readings(p, columns="2,3,7")
    q = _write(tmp_path, "a,b,c,d\n1,2,3,4\n", "named.csv")
    np.testing.assert_array_equal(read_readings(q, columns="b,c,d").data(), [[2, 3, 4]])
    with pytest.raises(InputError, match="no column named e"):
        read_readings(q, columns="b,c,e")


def test_motioncal_raw_lines(tmp_path):
    text = "garbage\nRaw:8192,0,-8192,16,32,-16,100,-200,300\nUni:1,2,3\nRaw:0,8192,0,0,0,0,10,20,30\n"
    r = read_readings(_write(tmp_path, text, "raw.txt"))
    assert r.format == "raw"
    np.testing.assert_allclose(r.data("accel"), [[1, 0, -1], [0, 1, 0]])
    np.testing.assert_allclose(r.data("mag"), [[10, -20, 30], [1, 2, 3]])
    np.testing.assert_allclose(r.arrays["gyro"][0], [1, 2, -1])


def test_bad_row_names_file_and_line(tmp_path):
    p = _write(tmp_path, "x,y,z\n1,2,3\n4,five,6\n7,8,9\n")
    with pytest.raises(InputError) as e:
        read_readings(p)
    assert str(e.value).startswith(f"{p}:3: ") and "--skip-bad-rows" in str(e.value)
    r = read_readings(p, skip_bad_rows=True)
    assert r.skipped == 1 and r.skipped_lines == [3] and r.n == 2


def test_wrong_field_count_and_nonfinite(tmp_path):
    p = _write(tmp_path, "x,y,z\n1,2,3\n4,5\n")
    with pytest.raises(InputError, match=r":3: expected 3 fields, found 2"):
        read_readings(p)
    q = _write(tmp_path, "x,y,z\n1,2,3\n4,nan,6\n", "nan.csv")
    with pytest.raises(InputError, match=r":3: NaN or infinite"):
        read_readings(q)


def test_empty_header_only_and_no_xyz(tmp_path):
    with pytest.raises(InputError, match="empty"):
        read_readings(_write(tmp_path, "# nothing\n\n", "e.csv"))
    with pytest.raises(InputError, match="header only"):
        read_readings(_write(tmp_path, "x,y,z\n", "h.csv"))
    with pytest.raises(InputError, match="no x,y,z columns"):
        read_readings(_write(tmp_path, "a,b,c\n1,2,3\n", "n.csv"))


@pytest.mark.parametrize("skip", [False, True])
def test_a_row_of_another_width_split_on_whitespace_is_named_in_any_block(tmp_path, skip):
    """A space-separated row with more (or fewer) fields than the others is named, or skipped, whatever the
    file's blocks: numpy's fast path once read the first three fields of a wider row and said nothing
    (found by hypothesis in tests/readings/test_properties.py)."""
    rows = [f"{i} {i + 1} {2 * i}" for i in range(40)]
    for odd in ("1 2 3 4 5 6", "1 2 3 4"):
        for pos in (5, 20, 40):
            p = tmp_path / "odd.txt"
            p.write_text("\r\n".join(rows[:pos] + [odd] + rows[pos:]))
            fields = len(odd.split())
            for block_bytes in (64, 256, 1 << 20):
                if skip:
                    parts = list(iter_readings(p, skip_bad_rows=True, block_bytes=block_bytes))
                    assert sum(q.n for q in parts) == 40
                    assert [ln for q in parts for ln in q.skipped_lines] == [pos + 1]
                else:
                    with pytest.raises(InputError, match=f":{pos + 1}: expected 3 fields, found {fields}"):
                        list(iter_readings(p, block_bytes=block_bytes))
            with pytest.raises(InputError, match=f"expected 3 fields, found {fields}"):
                read_readings(p)
