"""``python -m server``: run the app with uvicorn on DPAG_HOST (default 127.0.0.1) and DPAG_PORT (default 8000)."""

import uvicorn

from server.config import Settings


def main() -> None:
    s = Settings.from_env()
    uvicorn.run("server.app:app", host=s.host, port=s.port, log_level=s.log_level, timeout_graceful_shutdown=3)


if __name__ == "__main__":
    main()
