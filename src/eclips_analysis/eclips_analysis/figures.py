"""What every figure of the project shares: one way to write and release it."""
from pathlib import Path


def save_figure(fig, path: Path, dpi: int = 110) -> Path:
    """Lay out, write and close ``fig`` (figures are never shown: Agg backend)."""
    import matplotlib.pyplot as plt
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
