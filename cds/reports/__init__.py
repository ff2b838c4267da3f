"""Report machinery shared by every cds report: safe jinja2 HTML -> weasyprint PDF."""

from .render import (
    BANNER_TEXT,
    Appendix,
    banner_html,
    data_only_fetcher,
    ensure_inside,
    environment,
    figure_data_uri,
    html_to_pdf,
    new_figure,
    output_path,
    render_html,
    render_many,
    render_pdf,
    safe_filename,
    warm_up,
)

__all__ = [
    "BANNER_TEXT",
    "Appendix",
    "banner_html",
    "data_only_fetcher",
    "ensure_inside",
    "environment",
    "figure_data_uri",
    "html_to_pdf",
    "new_figure",
    "output_path",
    "render_html",
    "render_many",
    "render_pdf",
    "safe_filename",
    "warm_up",
]
