"""Bad inputs refused before any work, or skipped by name (issue 27, section 3): a Dask scheduler
that is no scheduler, a demo too large to render, an image whose header claims a size no decoder
takes, and the listing of an image folder (hidden files and folders, broken links, an image
replaced by a truncated copy)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import cv2
import pytest

from colmap_sdr.cli import main
from colmap_sdr.colmap.features import list_images
from colmap_sdr.locations.distributed import DistributedOptions
from colmap_sdr.locations.distributed import executors
from colmap_sdr.pipeline import reconstruct as reconstruct_module
from colmap_sdr.pipeline.reconstruct import run_reconstruct
from colmap_sdr.pipeline.report import report_text

COMMAND = [sys.executable, "-m", "colmap_sdr.cli", "--log_level", "WARNING"]


def one_sentence_error(err: str, *parts: str) -> str:
    err = err.strip()
    assert err.startswith("colmap-sdr: error:"), err
    assert len(err.splitlines()) == 1, err
    for part in parts:
        assert part in err, err
    return err


def mapper_args(database: Path, output: Path, *extra: str) -> list[str]:
    return ["--log_level", "WARNING", "mapper", "--database_path", str(database),
            "--image_path", str(database.parent.parent / "images"), "--output_path", str(output),
            *extra]


# --- a Dask scheduler that cannot be used ------------------------------------------------------


def test_a_scheduler_that_is_no_address_is_refused_before_any_work(mapper_project, tmp_path,
                                                                   capsys):
    pytest.importorskip("dask.distributed")
    # This small model would never reach the distributed SDR: the flag must still be checked.
    assert main(mapper_args(mapper_project, tmp_path / "out", "--scheduler", "notaurl")) == 2
    one_sentence_error(capsys.readouterr().err, "notaurl", "Dask scheduler", "port")
    assert not (tmp_path / "out").exists()


def test_an_unreachable_scheduler_is_refused_before_any_image_is_read(scene_images, tmp_path,
                                                                      capsys, monkeypatch):
    pytest.importorskip("dask.distributed")
    monkeypatch.setattr(executors, "SCHEDULER_TIMEOUT_S", 1.0, raising=False)

    def no_image_may_be_read(*args, **kwargs):
        raise AssertionError("the image folder was read")

    monkeypatch.setattr(reconstruct_module, "list_images", no_image_may_be_read)
    output = tmp_path / "out"
    start = time.monotonic()
    code = main(["--log_level", "WARNING", "reconstruct", str(scene_images), "--output_path",
                 str(output), "--scheduler", "tcp://127.0.0.1:1"])
    err = capsys.readouterr().err
    assert code == 2, err
    one_sentence_error(err, "tcp://127.0.0.1:1", "Dask scheduler")
    assert time.monotonic() - start < 10
    assert not output.exists()


def test_a_server_that_is_no_dask_scheduler_is_refused():
    pytest.importorskip("dask.distributed")
    server = socket.create_server(("127.0.0.1", 0))

    def answer_like_a_web_server():
        with server:
            connection, _ = server.accept()
            with connection:
                connection.sendall(b"HTTP/1.0 400 Bad Request\r\n\r\n" * 4)
                time.sleep(0.5)

    thread = threading.Thread(target=answer_like_a_web_server, daemon=True)
    thread.start()
    address = f"tcp://127.0.0.1:{server.getsockname()[1]}"
    options = DistributedOptions(executor="dask", scheduler_address=address, show_progress=False)
    with pytest.raises(ValueError, match="no Dask scheduler"):
        executors.check_executor(options, None)
    thread.join(5)


def test_a_live_scheduler_passes_the_check():
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        options = DistributedOptions(executor="dask", scheduler_address=cluster.scheduler_address)
        executors.check_executor(options, None)


# --- the demo scene ----------------------------------------------------------------------------


def demo_environment(tmp_path: Path) -> tuple[Path, dict[str, str]]:
    """A temporary folder of its own for the demo's scene, and the environment that selects it."""
    temporary = tmp_path / "tmp"
    temporary.mkdir()
    return temporary, {**os.environ, "TMPDIR": str(temporary)}


def test_a_demo_too_large_is_refused_at_once_and_leaves_no_folder(tmp_path):
    temporary, environment = demo_environment(tmp_path)
    # Unbounded, 1e9 images took all memory for 24 minutes; the refusal takes the imports.
    run = subprocess.run([*COMMAND, "reconstruct", "--demo", "--demo_num_images", "1000000000"],
                         capture_output=True, text=True, timeout=60, env=environment)
    assert run.returncode == 2, run.stderr
    one_sentence_error(run.stderr, "--demo_num_images", "1000000000")
    assert list(temporary.iterdir()) == []


def test_a_refused_demo_leaves_no_temporary_folder(tmp_path, monkeypatch, capsys):
    import tempfile

    temporary, _ = demo_environment(tmp_path)
    monkeypatch.setattr(tempfile, "tempdir", str(temporary))
    assert main(["reconstruct", "--demo", "--demo_num_images", "2"]) == 2
    one_sentence_error(capsys.readouterr().err, "--demo_num_images")
    # Refused after the scene was rendered (a config that does not parse): the folder goes too.
    config = tmp_path / "bad.toml"
    config.write_text("[extraction\n")
    assert main(["--log_level", "WARNING", "reconstruct", "--demo", "--demo_num_images", "4",
                 "--config", str(config)]) == 2
    one_sentence_error(capsys.readouterr().err, "bad.toml")
    assert list(temporary.iterdir()) == []
    # A scheduler that is none is refused before the scene is rendered.
    assert main(["--log_level", "WARNING", "reconstruct", "--demo", "--demo_num_images", "4",
                 "--scheduler", "notaurl"]) == 2
    captured = capsys.readouterr()
    one_sentence_error(captured.err, "notaurl")
    assert "rendered" not in captured.out
    assert list(temporary.iterdir()) == []
    # So is an output folder it could not write to: not empty, or a file.
    full = tmp_path / "full"
    full.mkdir()
    (full / "notes.txt").write_text("mine")
    afile = tmp_path / "afile"
    afile.write_text("mine")
    for output in (full, afile):
        assert main(["--log_level", "WARNING", "reconstruct", "--demo", "--demo_num_images", "4",
                     "--output_path", str(output)]) == 2
        captured = capsys.readouterr()
        one_sentence_error(captured.err, str(output))
        assert "rendered" not in captured.out
    assert list(temporary.iterdir()) == []
    assert (full / "notes.txt").read_text() == afile.read_text() == "mine"


def test_sigterm_stops_the_demo_synthesis(tmp_path):
    temporary, environment = demo_environment(tmp_path)
    process = subprocess.Popen(
        [*COMMAND, "reconstruct", "--demo", "--demo_num_images", "1000", "--output_path",
         str(tmp_path / "out")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=environment)
    try:
        deadline = time.monotonic() + 120
        while not list(temporary.glob("colmap_sdr_demo_*/images/*.png")):
            assert process.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        process.send_signal(signal.SIGTERM)
        start = time.monotonic()
        _, err = process.communicate(timeout=120)
    finally:
        process.kill()
    assert process.returncode == 143, err
    assert err.strip().startswith("colmap-sdr: terminated (SIGTERM)"), err
    assert time.monotonic() - start < 5
    assert list(temporary.iterdir()) == []


# --- what the image listing skips, and why -----------------------------------------------------


def png_header(width: int, height: int) -> bytes:
    """A PNG whose header claims ``width`` x ``height`` grey pixels over a few rows of data."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    rows = zlib.compress(b"\x00" * (width + 1) * 4)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0,
                                                                0, 0, 0))
            + chunk(b"IDAT", rows) + chunk(b"IEND", b""))


def jpeg_claiming(width: int, height: int, image: Path) -> bytes:
    """``image`` as a JPEG whose frame header claims ``width`` x ``height``."""
    data = bytearray(cv2.imencode(".jpg", cv2.imread(str(image)))[1].tobytes())
    frame = data.find(b"\xff\xc0")
    data[frame + 5:frame + 9] = struct.pack(">HH", height, width)
    return bytes(data)


@pytest.fixture
def image_copies(scene_images, tmp_path) -> Path:
    folder = tmp_path / "images"
    shutil.copytree(scene_images, folder)
    return folder


def test_an_image_whose_header_claims_a_huge_size_is_skipped_by_name(image_copies):
    names = sorted(p.name for p in image_copies.iterdir())
    (image_copies / "huge.png").write_bytes(png_header(60000, 60000))
    # OpenCV decodes this one at 1/8 scale without complaint; pycolmap would then allocate
    # 60000 x 60000 pixels.
    (image_copies / "huge.jpg").write_bytes(jpeg_claiming(60000, 60000, image_copies / names[0]))
    # Under OpenCV's limit, but pycolmap aborts the whole extraction on this one.
    (image_copies / "large.jpg").write_bytes(jpeg_claiming(27000, 27000, image_copies / names[0]))
    # OpenCV reads WebP, pycolmap does not.
    (image_copies / "picture.webp").write_bytes(b"RIFF\x00\x00\x00\x00WEBPVP8 ")
    listing = list_images(image_copies)
    assert list(listing.names) == names
    skipped = dict(listing.skipped)
    assert sorted(skipped) == ["huge.jpg", "huge.png", "large.jpg", "picture.webp"]
    for name in ("huge.jpg", "huge.png"):
        assert "60000 x 60000" in skipped[name]
    assert "27000 x 27000" in skipped["large.jpg"]
    assert skipped["picture.webp"] == "not an image format pycolmap reads"


def test_a_file_name_that_is_not_utf8_is_skipped_by_name(image_copies):
    names = sorted(p.name for p in image_copies.iterdir())
    odd = os.fsdecode(b"caf\xe9.png")
    shutil.copy(image_copies / names[0], image_copies / odd)
    listing = list_images(image_copies)
    assert list(listing.names) == names
    assert dict(listing.skipped) == {"caf\\udce9.png": "its name is not valid UTF-8"}


def test_hidden_files_and_folders_and_broken_links_are_skipped_by_name(image_copies, tmp_path):
    names = sorted(p.name for p in image_copies.iterdir())
    image = image_copies / names[0]
    shutil.copy(image, image_copies / ".hidden.png")
    (image_copies / ".thumbnails").mkdir()
    shutil.copy(image, image_copies / ".thumbnails" / "small.png")
    (image_copies / "dangling.png").symlink_to(tmp_path / "nothing.png")
    os.mkfifo(image_copies / "pipe.png")  # would block a reader for ever
    (tmp_path / "elsewhere").mkdir()
    (image_copies / "linked").symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    (image_copies / "sub").mkdir()
    shutil.copy(image, image_copies / "sub" / "copy.png")
    (image_copies / "sub" / "notes.txt").write_text("not an image")
    listing = list_images(image_copies)
    assert list(listing.names) == [*names, "sub/copy.png"]
    skipped = dict(listing.skipped)
    assert sorted(skipped) == [".hidden.png", ".thumbnails/", "dangling.png", "linked/",
                               "pipe.png", "sub/notes.txt"]
    assert "hidden" in skipped[".hidden.png"] and "hidden" in skipped[".thumbnails/"]
    assert "broken symbolic link" in skipped["dangling.png"]
    assert "not a regular file" in skipped["pipe.png"]
    assert "symbolic link to a folder" in skipped["linked/"]


def test_a_subfolder_that_cannot_be_read_is_named(image_copies, monkeypatch):
    (image_copies / "locked").mkdir()
    scandir = os.scandir

    def permission_denied_in_locked(path):
        if Path(path).name == "locked":
            raise PermissionError(13, "Permission denied", str(path))
        return scandir(path)

    # The tests may run as root, whom file modes do not stop.
    monkeypatch.setattr(os, "scandir", permission_denied_in_locked)
    listing = list_images(image_copies)
    assert len(listing.names) == 6
    assert dict(listing.skipped) == {"locked/": "folder cannot be read (permission denied)"}


def test_an_image_replaced_by_a_truncated_copy_is_skipped_by_name(api_run, image_copies,
                                                                 tmp_path):
    first_output, _ = api_run
    output = tmp_path / "out"
    shutil.copytree(first_output, output)
    names = sorted(p.name for p in image_copies.iterdir())
    data = (image_copies / names[0]).read_bytes()
    (image_copies / names[0]).write_bytes(data[: len(data) // 3])
    result = run_reconstruct(image_copies, output, overwrite=True)
    report = json.loads((output / "report.json").read_text())
    assert [entry["file"] for entry in report["skipped_files"]] == [names[0]]
    assert "cannot be decoded" in report["skipped_files"][0]["reason"]
    assert f"{names[0]}: cannot be decoded" in report_text(report)
    # The summary names the first 20; report.json holds every one.
    report["skipped_files"] = [{"file": f"junk{i}.txt", "reason": "not an image format pycolmap reads"}
                               for i in range(25)]
    text = report_text(report)
    assert "skipped 25 files:" in text and "junk19.txt" in text and "junk20.txt" not in text
    assert "... and 5 more (report.json lists every one)" in text
    assert result.report["database"]["num_images"] == len(names) - 1
    assert result.reconstructions[0].num_reg_images() == len(names) - 1
    assert result.reconstructions[0].find_image_with_name(names[0]) is None


def test_unreadable_files_are_counted_and_named_in_the_summary(image_copies, tmp_path, capsys):
    (image_copies / "notes.txt").write_text("not an image")
    (image_copies / ".DS_Store").write_bytes(b"\0\0\0\1Bud1")
    assert main(["--log_level", "WARNING", "reconstruct", str(image_copies), "--output_path",
                 str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert "2 files skipped" in out
    assert "notes.txt: not an image format pycolmap reads" in out and ".DS_Store: hidden file" in out
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert {e["file"] for e in report["skipped_files"]} == {"notes.txt", ".DS_Store"}



def test_an_image_under_8_px_a_side_is_not_called_corrupt(tmp_path):
    # Decoded at an eighth of its size to check it, an 8 x 6 PNG left nothing and was named
    # "cannot be decoded"; it decodes (and then has no features, like any blank image).
    import cv2
    import numpy as np

    from colmap_sdr.colmap.images import list_images

    cv2.imwrite(str(tmp_path / "tiny.png"), np.zeros((6, 8), np.uint8))
    listing = list_images(tmp_path)
    assert listing.names == ("tiny.png",) and listing.skipped == ()
