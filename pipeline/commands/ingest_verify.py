"""`modalink ingest --verify`: a full check of each MCAP log before it is ingested."""
from __future__ import annotations

from pathlib import Path


def verify_logs(ui, logs) -> None:
    """Check every record and CRC of each MCAP file among ``logs`` (raises InputError on the first fault)."""
    from stages.sources.mcap_verify import verify_mcap

    for log in logs:
        p = Path(log)
        files = [p] if p.suffix.lower() == ".mcap" else sorted(p.glob("*.mcap")) if p.is_dir() else []
        if not files:
            ui.warn(f"{p}: --verify checks MCAP files; this log is not one (ingest checks what its format allows)")
        for f in files:
            c = verify_mcap(f)
            for w in c.warnings:
                ui.warn(f"{f}: {w}")
            ui.info(f"{f}: verified {c.records} records ({c.chunks} chunks, {c.messages} messages); CRCs checked: "
                    f"{c.chunks_crc_checked} chunk(s), data section {'yes' if c.data_crc_checked else 'none written'}, "
                    f"summary {'yes' if c.summary_crc_checked else 'none written'}")
