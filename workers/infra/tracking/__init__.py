"""MLflow, in one thin place, in six modules along its seams: the URI as text (``uris``), where it and its
password come from (``sources``), what a failed call means (``failures``), how the UI opens an experiment
(``ui``), the store checked before a run writes (``checks``) and the run itself (``tracker``). Their public
names are this package's, as they were when it was one module.

Only the driver writes to MLflow (many processes writing one SQLite file is fragile); workers and the
learner return plain data.
"""

from workers.errors import TrackingError
from workers.infra.tracking.checks import (
    CERT_PATH_ENV,
    INSECURE_TLS_ENV,
    SQLITE_HEADER,
    check_names,
    check_not_deleted,
    check_reachable,
    check_sqlite_file,
    check_sqlite_writable,
    check_writable,
    tls_context,
    tls_refusal,
)
from workers.infra.tracking.failures import (
    http_status,
    outage_error,
    store_fault,
    store_fault_error,
    unauthorized,
    unreachable,
    write_refusal,
)
from workers.infra.tracking.sources import (
    ANY_PASSWORD_ENV,
    IMDS_DISABLED_ENV,
    IMDS_ENDPOINT,
    IMDS_ENDPOINT_ENV,
    PASSWORD_ENV,
    PASSWORD_FILE_ENV,
    PASSWORD_SSM_ENV,
    aws_region,
    basic_auth,
    password_from_file,
    password_from_ssm,
    resolve_uri,
    with_password,
    with_password_file,
)
from workers.infra.tracking.tracker import (
    MODEL_REQUIREMENTS,
    QUIET_ENV,
    Tracker,
    describe,
    experiment_of,
    model_requirements,
    open_client,
    param_text,
    quiet,
    quiet_mlflow,
)
from workers.infra.tracking.ui import (
    EXPERIMENT_KIND_TAG,
    MODEL_TRAINING,
    MODEL_TRAINING_VIEW,
    browse_hint,
    runs_page,
)
from workers.infra.tracking.uris import (
    DATABASE_PORTS,
    DEFAULT_URI,
    SECRET_PARAMS,
    SUPPORTED,
    check_uri,
    has_password,
    masked,
    mlflow_uri,
    sqlite_path,
    without_password,
    without_userinfo,
)

__all__ = ["TrackingError", "DEFAULT_URI", "DATABASE_PORTS", "SUPPORTED", "check_uri", "SECRET_PARAMS", "masked", "without_userinfo", "mlflow_uri", "without_password", "has_password", "sqlite_path", "resolve_uri", "PASSWORD_ENV", "ANY_PASSWORD_ENV", "PASSWORD_FILE_ENV", "PASSWORD_SSM_ENV", "password_from_file", "IMDS_ENDPOINT_ENV", "IMDS_DISABLED_ENV", "IMDS_ENDPOINT", "aws_region", "password_from_ssm", "with_password_file", "with_password", "basic_auth", "unreachable", "store_fault", "store_fault_error", "outage_error", "unauthorized", "http_status", "write_refusal", "EXPERIMENT_KIND_TAG", "MODEL_TRAINING", "MODEL_TRAINING_VIEW", "runs_page", "browse_hint", "check_names", "SQLITE_HEADER", "check_sqlite_file", "check_not_deleted", "CERT_PATH_ENV", "INSECURE_TLS_ENV", "tls_context", "tls_refusal", "check_writable", "check_reachable", "check_sqlite_writable", "QUIET_ENV", "quiet", "quiet_mlflow", "experiment_of", "describe", "open_client", "Tracker", "MODEL_REQUIREMENTS", "model_requirements", "param_text"]
