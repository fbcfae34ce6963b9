"""`guidelube fis eval --data` (the one CSV reader, guidelube.csvread, that `train` uses too)
on hostile files issue 23 did not name: a record continued over many lines by quoted
newlines, and lines that end in CR alone."""

from __future__ import annotations

import re

from test_hostile_input import FRICTION_MODEL, _peak_rss_mib, cli, one_line_refusal


def test_a_record_quoted_over_many_lines_is_refused_at_its_start_with_memory_bounded(
        tmp_path):
    # a quoted newline continues a record on the next line: 48 lines of 120k fields each
    # (840 kB, each within the line limit) were gathered into one record of 5.8 million
    # fields before its width was checked; refused now once the record passes the limit
    path = tmp_path / "quoted.csv"
    fields = ",".join(str(100000 + i) for i in range(120_000))
    with path.open("w") as fh:
        fh.write("speed_rpm,doc_mm,feed_mm_rev\n250,0.5,0.1\n\"a\n")
        for _ in range(48):
            fh.write(f'b",{fields},"\n')
        fh.write('"\n')
    rc, err, peak_mib = _peak_rss_mib(["fis", "eval", str(FRICTION_MODEL), "--data",
                                       str(path)], tmp_path)
    assert rc == 2, err
    assert re.fullmatch(r"guidelube: \S*quoted\.csv: line 3: a record \(quoted across lines "
                        r"3-\d+\) longer than 1,048,576 characters \(not a table of "
                        r"numbers\)\n", err), err
    # the process itself is about 40 MiB; the record gathered whole was hundreds more
    assert peak_mib < 120, peak_mib


def test_a_record_quoted_over_two_short_lines_is_still_one_row(tmp_path, capsys):
    path = tmp_path / "two.csv"
    path.write_bytes(b'speed_rpm,doc_mm,feed_mm_rev\n"250\n",0.5,0.1\n500,x,0.1\n')
    code, out, err = cli(capsys, "fis", "eval", str(FRICTION_MODEL), "--data", str(path))
    assert code == 2 and out == ""
    assert one_line_refusal(err) == f"guidelube: {path}: line 4, column doc_mm: 'x' is not a number"


def test_lines_that_end_in_cr_alone_are_named_so_not_with_the_csv_module_s_advice(
        tmp_path, capsys):
    path = tmp_path / "mac.csv"
    path.write_bytes(b"speed_rpm,doc_mm,feed_mm_rev\r250,0.5,0.1\r500,1,0.25\r")
    code, out, err = cli(capsys, "fis", "eval", str(FRICTION_MODEL), "--data", str(path))
    assert code == 2 and out == ""
    assert one_line_refusal(err) == (f"guidelube: {path}: line 1: a line that ends in CR "
                                     "alone (lines must end in LF or CR LF)")


def test_a_missing_column_message_escapes_control_characters_and_stays_short(tmp_path,
                                                                              capsys):
    # the header's names were printed as they are: a terminal escape reached the terminal,
    # a NUL and a second BOM were invisible, and 100,000 names made a 600 kB "line"
    path = tmp_path / "odd.csv"
    path.write_bytes(b"\xef\xbb\xbf\xef\xbb\xbfspeed_rpm,\x1b[31mred,nul\x00,"
                     + b",".join(b"c%d" % i for i in range(100_000)) + b"\n1,2,3\n")
    code, out, err = cli(capsys, "fis", "eval", str(FRICTION_MODEL), "--data", str(path))
    line = one_line_refusal(err)
    assert code == 2 and out == ""
    assert "\x1b" not in err and "\x00" not in err and "\ufeff" not in err
    assert line.startswith(f"guidelube: {path}: missing column speed_rpm, doc_mm, "
                           "feed_mm_rev (the header has '\\ufeffspeed_rpm', '\\x1b[31mred', "
                           "'nul\\x00', c0, ")
    assert line.endswith(", c16, ... (100003 in all))") and len(line) < 400
