"""Make the synthetic shard helper importable by the training tests."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
