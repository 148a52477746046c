"""`tdcr data fetch`: download the public real-robot datasets, pinned and checked.

The two datasets that ``tdcr fit`` is measured on (docs/calibration.md) live in
their authors' GitHub repositories. Each file is fetched from
``raw.githubusercontent.com`` at a fixed commit and kept only if its SHA-256 is
the one recorded here, so a fetched dataset is byte for byte the one the README's
figures were measured on. Files land under ``DIR`` in the same layout as
``../shared/data`` (``armlab-tdcr/``, ``opencr-ftdcr/``), so the same ``tdcr fit``
commands read either.

Nothing is ever half written or overwritten: each file is streamed into a
temporary file beside its destination while it is hashed; a dataset's files are
moved into place only when every one of them verified, and a file already there
with the right hash is skipped. A wrong hash or a network error is one line and
exit code 2, with nothing left behind. This is the only module of tdcr that
talks to the network (tdcr.calib reads the files, it never fetches them).
"""

from __future__ import annotations

import argparse
import hashlib
import http.client
import os
import shlex
import sys
import tempfile
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass
from pathlib import Path

from tdcr.control.exceptions import InputError
from tdcr.control.outputs import os_error_line

__all__ = ["Remote", "DATASETS", "FIT_COMMANDS", "BASE_URL", "URL_ENV", "DEFAULT_DIR", "add_data_arguments",
           "fetch", "run_data"]

BASE_URL = "https://raw.githubusercontent.com"
URL_ENV = "TDCR_DATA_URL"     # replaces BASE_URL (a mirror, or the test's local server)
DEFAULT_DIR = Path("data")
_CHUNK = 1 << 16


@dataclass(frozen=True)
class Remote:
    """One published file: where it is, where it goes, what it must hash to.

    Attributes
    ----------
    local : str
        Destination, relative to the fetch folder (``/``-separated).
    repo : str
        GitHub ``owner/name``.
    commit : str
        The commit the URL is pinned to (40 hex digits).
    path : str
        The file's path in the repository.
    sha256 : str
        Hex SHA-256 of the file's bytes.
    size : int
        Size in bytes (a longer download is cut off there and fails its hash).
    """

    local: str
    repo: str
    commit: str
    path: str
    sha256: str
    size: int

    def url(self, base: str = BASE_URL) -> str:
        """The file's URL under ``base``.

        Parameters
        ----------
        base : str
            Server root laid out like raw.githubusercontent.com.

        Returns
        -------
        str
            ``BASE/owner/name/COMMIT/path`` (the path percent-quoted).
        """
        return f"{base.rstrip('/')}/{self.repo}/{self.commit}/{urllib.parse.quote(self.path)}"


_ARMLAB = "ARM-Lab/Learning-Based-Position-Control-for-Continuum-Robots"
_OPENCR = "ContinuumRoboticsLab/opencr-mujoco"
_OPENCR_DATA = "9cdbaef4f47d7e85805465f42c427de7b3988a4e"
_OPENCR_RUN = "data/sysid/ftdcr_v4/tdcr_sysid_20260511-183002_analysis/tdcr_sysid_20260511-183002"

# Commits: the versions of these files that the figures in docs/calibration.md were
# measured on; hashes and sizes of those bytes (LF line endings, as committed).
DATASETS: dict[str, tuple[Remote, ...]] = {
    "armlab": (
        Remote("armlab-tdcr/Dataset.txt", _ARMLAB, "12ab19425b4ee7b666a07b821fa16a7ed8eb3edf", "Dataset/Dataset.txt",
               "85acb9a4deca9361f1ba86dca03b63d793a766da59316dcb245e57c83e2937a0", 1091459),
        Remote("armlab-tdcr/LICENSE", _ARMLAB, "b248b4850e7052de1b730cba5523ef5bf87aa5b9", "LICENSE",
               "6cad5898fef50b874d2b06bf55b7f96e4387e6801d233d8357be0dd598036300", 1064),
    ),
    "opencr-v4": (
        Remote("opencr-ftdcr/ftdcr_v4/tdcr_sysid_20260511-183002_train.csv", _OPENCR, _OPENCR_DATA,
               f"{_OPENCR_RUN}_train.csv", "1eddfda64b3cf51a7f6cdf3e88f088cbb70baa944be4e5ebb30ef397f76590af", 237242),
        Remote("opencr-ftdcr/ftdcr_v4/tdcr_sysid_20260511-183002_val.csv", _OPENCR, _OPENCR_DATA,
               f"{_OPENCR_RUN}_val.csv", "a69fd0e11c7e8ddbeb6828d7ca604f01e6c6bc45ea92311ae632e88302a751fe", 66337),
        Remote("opencr-ftdcr/ftdcr_v4/tdcr_sysid_20260511-183002_keypoints.csv", _OPENCR, _OPENCR_DATA,
               f"{_OPENCR_RUN}_keypoints.csv", "80a4b16c32ea20c13bc2952039188b642db59633df10fe3e54a85ac7b270a38c",
               303438),
        Remote("opencr-ftdcr/ftdcr_v4/tdcr_sysid_20260511-183002_tendon_pull.csv", _OPENCR, _OPENCR_DATA,
               f"{_OPENCR_RUN}_tendon_pull.csv", "5931b7e466acf0569debd89011879dee6aee7a816cb75a9721aa0f236e79a3c8",
               21578),
        Remote("opencr-ftdcr/configs/configs_generation_ftdcr_v4_sysid.json", _OPENCR, _OPENCR_DATA,
               "configs/generation/ftdcr_v4_sysid.json",
               "6660beccc31900f2458d975a2a8a71ea897cc19e456bf7d48e12d0526dcf0638", 2059),
        Remote("opencr-ftdcr/configs/configs_generation_ftdcr_v4_sysid_0326.json", _OPENCR, _OPENCR_DATA,
               "configs/generation/ftdcr_v4_sysid_0326.json",
               "fb289ba93ea2ab3b347c183b78f450fd16754a79ff02151620f0733f60c975f5", 2309),
        Remote("opencr-ftdcr/configs/configs_sysid_ftdcr_v4_pipeline.json", _OPENCR, _OPENCR_DATA,
               "configs/sysid/ftdcr_v4_pipeline.json",
               "504b142a6141741ef6c4a8a2f49dde35b08932cec0679845a4da5e39ecc8d539", 2206),
        Remote("opencr-ftdcr/LICENSE", _OPENCR, "75bc513f071cba561246505050914000703af696", "LICENSE",
               "66bb402ecef5c4982dffee51187722cae4fac50d75a71ad4457b1684ccf2a203", 1079),
    ),
}

# The `tdcr fit` command that reads each dataset, with {dir} the fetch folder (README's real-robot rows).
FIT_COMMANDS = {
    "armlab": "tdcr fit armlab:{dir}/armlab-tdcr/Dataset.txt --robot armlab_tdcr --out FIT_armlab.json",
    "opencr-v4": "tdcr fit opencr:{dir}/opencr-ftdcr/ftdcr_v4/tdcr_sysid_20260511-183002_train.csv "
                 "--test opencr:{dir}/opencr-ftdcr/ftdcr_v4/tdcr_sysid_20260511-183002_val.csv "
                 "--robot opencr_ftdcr_v4 --out FIT_opencr.json",
}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(_CHUNK), b""):
            h.update(block)
    return h.hexdigest()


def _download(remote: Remote, url: str, dest: Path, timeout: float) -> Path:
    """Stream ``url`` into a temporary file beside ``dest``, check its hash; return the temporary file."""
    try:
        fd, tmp_name = tempfile.mkstemp(dir=dest.parent, prefix=f".{dest.name}.", suffix=".part")
    except OSError as e:
        raise InputError(os_error_line(e, str(dest.parent))) from e
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as out:
            n, got = _stream(url, out, remote.size, timeout, dest)
        if got != remote.sha256:
            raise InputError(f"{remote.local}: SHA-256 mismatch: expected {remote.sha256}, got {got} "
                             f"({n} bytes from {url}); nothing written")
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return tmp


def _stream(url: str, out, size: int, timeout: float, dest: Path) -> tuple[int, str]:
    """Copy at most ``size + 1`` bytes of ``url`` into ``out``; return (bytes, hex SHA-256)."""
    h = hashlib.sha256()
    n = 0
    try:
        with urllib.request.urlopen(url, timeout=timeout) as resp:
            # one byte more than published at most: a longer body fails its hash without filling a disk
            while n <= size:
                block = resp.read(min(_CHUNK, size + 1 - n))
                if not block:
                    break
                try:
                    out.write(block)
                except OSError as e:   # full disk, quota: not the network's fault
                    raise InputError(os_error_line(e, str(dest))) from e
                h.update(block)
                n += len(block)
    except urllib.error.HTTPError as e:
        raise InputError(f"{url}: HTTP {e.code} {e.reason}") from e
    except urllib.error.URLError as e:   # refused, DNS, timeout while connecting
        raise InputError(f"{url}: network error: {e.reason}") from e
    except (OSError, http.client.HTTPException) as e:   # timeout or reset mid-body
        raise InputError(f"{url}: network error: {e!r}") from e
    return n, h.hexdigest()


def _place(tmp: Path, dest: Path) -> None:
    """Move a verified temporary file to ``dest`` without ever replacing a file that appeared meanwhile."""
    try:
        os.link(tmp, dest)          # fails if dest exists: another fetch got there first
    except FileExistsError:
        if _sha256(dest) != _sha256(tmp):
            raise InputError(f"{dest}: appeared during the fetch and is not the published file; left as it is") from None
    except OSError:                 # no hard links on this filesystem (some network and FAT mounts)
        if dest.exists():
            raise InputError(f"{dest}: appeared during the fetch; left as it is") from None
        os.replace(tmp, dest)
        return
    tmp.unlink()


def fetch(files, folder, *, base_url: str | None = None, timeout: float = 30.0, log=print, force: bool = False) -> dict:
    """Download ``files`` into ``folder``, all or nothing, each checked against its SHA-256.

    Parameters
    ----------
    files : sequence of Remote
        What to fetch (a value of :data:`DATASETS`).
    folder : str or Path
        Destination root; ``Remote.local`` is relative to it. Created if missing.
    base_url : str, optional
        Replaces :data:`BASE_URL` (http or https). Default: the ``TDCR_DATA_URL``
        environment variable, else GitHub's raw file server.
    timeout : float
        Seconds without data before a download is abandoned.
    log : callable
        Receives one line per file (fetched or skipped).
    force : bool
        A file already there that is not the published one is renamed aside
        (``NAME.backup-TIME.EXT``, :func:`tdcr.control.outputs.backup_file`) and
        fetched again, instead of refusing.

    Returns
    -------
    dict
        ``{"fetched": [Path, ...], "skipped": [Path, ...]}``.

    Raises
    ------
    InputError
        A file already in ``folder`` that is not the published one (it is never
        overwritten), a hash mismatch, a network error, a folder that cannot be
        written. Nothing of this fetch is left behind then (its files move into
        place only once all verified); files that were already there stay.
    """
    base = base_url or os.environ.get(URL_ENV) or BASE_URL
    if urllib.parse.urlsplit(base).scheme not in ("http", "https") or not urllib.parse.urlsplit(base).netloc:
        raise InputError(f"--base-url / {URL_ENV}: expected an http(s):// URL, got {base!r}")
    root = Path(folder)
    todo, skipped, replace = [], [], []
    for r in files:
        dest = root / r.local
        if dest.is_file():
            got = _sha256(dest)
            if got == r.sha256:
                skipped.append(dest)
                log(f"{dest}: already there and verified, skipped")
                continue
            if not force:
                raise InputError(f"{dest}: already there but not the published file (SHA-256 {got}, "
                                 f"expected {r.sha256}); pass --force to fetch it again (the old one is kept as a "
                                 "backup beside it)")
            replace.append(dest)
        elif dest.exists() or dest.is_symlink():
            raise InputError(f"{dest}: exists and is not a file (a folder or a dangling link); left as it is")
        todo.append((r, dest))
    made, parts = [], []
    try:
        for r, dest in todo:
            made += _make_dirs(dest.parent)
            parts.append(_download(r, r.url(base), dest, timeout))
        for (r, dest), tmp in zip(todo, parts):
            if dest in replace:       # every file verified: only now is the wrong one moved aside
                from tdcr.control.outputs import backup_file
                log(f"{dest}: not the published file, moved to {backup_file(dest)}")
            _place(tmp, dest)
            log(f"{dest}: fetched, {r.size:,} bytes, SHA-256 verified")
    except BaseException:
        for tmp in parts:
            tmp.unlink(missing_ok=True)
        for d in reversed(made):
            _rmdir_if_empty(d)
        raise
    return {"fetched": [dest for _, dest in todo], "skipped": skipped}


def _make_dirs(folder: Path) -> list[Path]:
    """Create ``folder`` and its missing parents; return the ones created (outermost first)."""
    missing = [p for p in [folder, *folder.parents] if not p.exists()][::-1]
    for p in missing:
        try:
            p.mkdir()
        except OSError as e:
            raise InputError(os_error_line(e, str(p), "create the folder")) from e
    return missing


def _rmdir_if_empty(folder: Path) -> None:
    try:
        folder.rmdir()
    except OSError:
        pass


def add_data_arguments(p, add_common=lambda sp: None) -> None:
    """Add ``tdcr data``'s actions (``fetch``) and their options to ``p``.

    Parameters
    ----------
    p : argparse.ArgumentParser
        The ``data`` subcommand's parser.
    add_common : callable
        Adds the options every subcommand takes (``--debug``, ``--log-file``) to
        a parser, so that they also work after ``fetch``.
    """
    sub = p.add_subparsers(dest="data_command", metavar="ACTION")
    f = sub.add_parser("fetch", help="download a public dataset (pinned URLs, SHA-256 checked)",
                       description="Download a public real-robot dataset from its authors' repository at a pinned "
                                   "commit, check every file's SHA-256, and print the `tdcr fit` command that "
                                   "reads it. Files already there and verified are skipped; nothing is overwritten "
                                   "(--force keeps a backup of a file that differs).")
    f.add_argument("dataset", metavar="DATASET", help=f"one of {', '.join(DATASETS)}")
    f.add_argument("dir", nargs="?", default=str(DEFAULT_DIR), metavar="DIR",
                   help=f"destination folder (default: ./{DEFAULT_DIR}; same layout as ../shared/data)")
    f.add_argument("--base-url", metavar="URL",
                   help=f"download from this server instead of {BASE_URL} (also: the {URL_ENV} environment "
                        "variable); files are at URL/OWNER/REPO/COMMIT/PATH")
    f.add_argument("--timeout", type=float, default=30.0, metavar="S", help="network timeout in s (default 30)")
    f.add_argument("--force", action="store_true", help="a file already there that is not the published one is "
                   "renamed to NAME.backup-TIME beside it and fetched again (default: refuse)")
    add_common(f)


def run_data(args) -> int:
    """Run ``tdcr data fetch DATASET [DIR]``: fetch, then print the ``tdcr fit`` command that reads it.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed by the parser :func:`add_data_arguments` built.

    Returns
    -------
    int
        0; user and network errors raise :class:`InputError` (exit code 2).
    """
    if getattr(args, "data_command", None) != "fetch":
        raise InputError("expected an action: tdcr data fetch DATASET [DIR]")
    if args.dataset not in DATASETS:
        raise InputError(f"DATASET: unknown {args.dataset!r}; choose one of {', '.join(DATASETS)}")
    if not (args.timeout > 0):
        raise InputError(f"--timeout: expected a number of seconds > 0, got {args.timeout}")
    try:
        res = fetch(DATASETS[args.dataset], args.dir, base_url=args.base_url, timeout=args.timeout,
                    log=lambda line: print(line, file=sys.stderr), force=getattr(args, "force", False))
    except InputError as e:
        if "network error" not in str(e):
            raise
        # offline: say what to do instead (a mirror, or the files by hand: this command then checks them)
        by_hand = "; ".join(f"{r.url()} -> {Path(args.dir) / r.local}" for r in DATASETS[args.dataset])
        raise InputError(f"{e}. Offline? Use --base-url MIRROR, or download by hand ({by_hand}) and run this "
                         "command again: it checks the files' SHA-256 and keeps them") from None
    n, k = len(res["fetched"]), len(res["skipped"])
    print(f"{args.dataset}: {n} file(s) fetched, {k} already there, into {args.dir}")
    print("fit it with:\n  " + FIT_COMMANDS[args.dataset].format(dir=shlex.quote(Path(args.dir).as_posix())))
    return 0


def add_data(p: argparse.ArgumentParser):
    """``tdcr data``'s options; returns its runner."""
    from tdcr.control.cli.common import add_common_options
    add_data_arguments(p, add_common_options)
    return run_data


COMMANDS = {"data": ("download the public real-robot datasets (tdcr data fetch armlab|opencr-v4 [DIR])", add_data)}
