"""What people look at: figures and colours (figures, maps) and self-contained HTML pages (html)."""
