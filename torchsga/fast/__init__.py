"""The fused fast path for crawler training (a C kernel built at install time, or on first use)."""

from torchsga.fast.engine import (FusedJSJCrawler, FusedQCrawler, FusedSGACrawler, NotApplicable, StructLayoutError,
                                  fused_engine)

__all__ = ["FusedJSJCrawler", "FusedQCrawler", "FusedSGACrawler", "NotApplicable", "StructLayoutError", "fused_engine"]
