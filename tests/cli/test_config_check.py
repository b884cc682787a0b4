"""``config --check`` says not-ok wherever ``run`` would then refuse or crash, naming the key;
``run`` refuses the same files up front instead of a traceback."""

from __future__ import annotations

import logging
import socket

import pytest

from companion.cli import main

CASES = {
    "unknown_matcher_key": ("[vision.matcher]\nbogus = 1\n", "vision.matcher.bogus"),
    "missing_map": ('[vision]\nmap = "{tmp}/no/map"\n', "vision.map: map not found"),
    "map_with_camera": ('[camera]\nsource = "dir:{tmp}"\n[vision]\nmap = "{tmp}/nomap.tif"\n',
                        "vision.map"),
    "log_in_missing_folder": ('[logging]\nfile = "{tmp}/no/dir/x.log"\n',
                              "logging.file: folder"),
    "baud_float": ("[link]\nbaud = 1e23\n", "link.baud"),
    "baud_huge": ("[link]\nbaud = 100000000000000000000000\n", "link.baud"),
    "baud_zero": ("[link]\nbaud = 0\n", "link.baud"),
    "missing_camera_folder": ('[camera]\nsource = "dir:{tmp}/frames"\n', "camera.source"),
    "missing_calibration": ('[camera]\ncalibration = "{tmp}/cam.yaml"\n', "camera.calibration"),
    **{f"missing_{key}": ('[telemetry.mqtt]\nurl = "mqtts://u@broker"\n'
                          f'{key} = "{{tmp}}/no/{key}"\n'
                          + ('cert_file = "{tmp}/cert.pem"\n' if key == "key_file" else
                             'key_file = "{tmp}/key.pem"\n' if key == "cert_file" else ""),
                          f"telemetry.mqtt.{key}: {{tmp}}/no/{key} does not exist")
       for key in ("ca_file", "cert_file", "key_file", "password_file")},
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_check_refuses_what_run_would(tmp_path, capfd, case):
    text, expect = CASES[case]
    for name in ("cert.pem", "key.pem"):
        (tmp_path / name).write_text("x")
    path = tmp_path / "c.toml"
    path.write_text(text.format(tmp=tmp_path))
    assert main(["config", "--check", str(path)]) == 2
    err = capfd.readouterr().err
    assert expect.format(tmp=tmp_path) in err and "Traceback" not in err


def test_check_refuses_a_binary_file_in_one_line(tmp_path, capfd):
    path = tmp_path / "c.toml"
    path.write_bytes(bytes(range(256)) * 8)
    assert main(["config", "--check", str(path)]) == 2
    err = capfd.readouterr().err
    assert err.count("\n") == 1 and "not a TOML text file" in err


def test_check_accepts_files_that_exist(tmp_path, capfd):
    for name in ("ca.pem", "pw"):
        (tmp_path / name).write_text("x")
    path = tmp_path / "c.toml"
    path.write_text(f'[logging]\nfile = "{tmp_path}/x.log"\n[telemetry.mqtt]\n'
                    f'url = "mqtts://u@broker"\nca_file = "{tmp_path}/ca.pem"\n'
                    f'password_file = "{tmp_path}/pw"\n')
    assert main(["config", "--check", str(path)]) == 0, capfd.readouterr().err


def test_run_refuses_a_log_file_in_a_missing_folder(tmp_path, capfd):
    path = tmp_path / "c.toml"
    path.write_text(f'[logging]\nfile = "{tmp_path}/no/x.log"\n')
    assert main(["run", "--config", str(path)]) == 2
    err = capfd.readouterr().err
    assert "logging.file: folder" in err and "Traceback" not in err


@pytest.mark.parametrize("scheme", ["tcpin", "udpin"])
def test_run_refuses_an_address_in_use(capfd, scheme):
    """Another program holds the port: one clear error and exit 2, not an info line and a
    service that waits for ever."""
    kind = socket.SOCK_STREAM if scheme == "tcpin" else socket.SOCK_DGRAM
    with socket.socket(socket.AF_INET, kind) as holder:
        holder.bind(("127.0.0.1", 0))
        if kind == socket.SOCK_STREAM:
            holder.listen()
        port = holder.getsockname()[1]
        rc = main(["run", "--connect", f"{scheme}:127.0.0.1:{port}", "--camera", "none"])
    err = capfd.readouterr().err
    assert rc == 2 and f"127.0.0.1:{port} is already in use" in err


def test_link_logs_an_address_in_use_as_an_error(caplog):
    import asyncio

    from companion.mavlink.link import MavlinkLink
    from companion.mavlink.options import LinkOptions

    async def main_() -> None:
        link = MavlinkLink(LinkOptions(connect=f"tcpin:127.0.0.1:{port}", reconnect_s=0.1))
        await link.start()
        for _ in range(100):
            if link.counters["connection_errors"] >= 2:
                break
            await asyncio.sleep(0.05)
        await link.close()

    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        asyncio.run(main_())
    errors = [r for r in caplog.records if r.levelno == logging.ERROR]
    assert len(errors) == 1 and "address already in use" in errors[0].getMessage()
