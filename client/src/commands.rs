//! One function per `ciql` command: build the request, call, print (text or --json).
use std::process::ExitCode;

use ciql_proto::v1::{system_client::SystemClient, GetInfoRequest};
use tonic::metadata::MetadataValue;
use tonic::Request;
use tonic_health::pb::{health_check_response::ServingStatus, health_client::HealthClient, HealthCheckRequest};

use crate::Conn;

impl Conn {
    /// Wraps a request message, adding the bearer token when one is configured.
    pub fn request<T>(&self, message: T) -> anyhow::Result<Request<T>> {
        let mut request = Request::new(message);
        if let Some(token) = &self.token {
            let value = MetadataValue::try_from(format!("Bearer {token}"))
                .map_err(|_| anyhow::anyhow!("--token holds characters not allowed in a header"))?;
            request.metadata_mut().insert("authorization", value);
        }
        Ok(request)
    }
}

pub async fn health(conn: &Conn, service: String) -> anyhow::Result<ExitCode> {
    let mut client = HealthClient::new(conn.channel.clone());
    let status = client.check(HealthCheckRequest { service: service.clone() }).await?.into_inner().status();
    let name = status.as_str_name();
    if conn.json {
        println!("{}", serde_json::json!({ "service": service, "status": name }));
    } else {
        println!("{name}");
    }
    Ok(if status == ServingStatus::Serving { ExitCode::SUCCESS } else { ExitCode::FAILURE })
}

pub async fn info(conn: &Conn) -> anyhow::Result<ExitCode> {
    let mut client = SystemClient::new(conn.channel.clone());
    let info = client.get_info(conn.request(GetInfoRequest {})?).await?.into_inner();
    if conn.json {
        println!(
            "{}",
            serde_json::json!({
                "version": info.version,
                "libtorch_version": info.libtorch_version,
                "mujoco_version": info.mujoco_version,
                "devices": info.devices,
                "schema_version": info.schema_version,
                "uptime_s": info.uptime_s,
            })
        );
    } else {
        println!("ciqld      {}", info.version);
        println!("libtorch   {}", info.libtorch_version);
        println!("mujoco     {}", info.mujoco_version);
        println!("devices    {}", info.devices.join(", "));
        println!("schema     {}", info.schema_version);
        println!("uptime     {:.1} s", info.uptime_s);
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn conn(token: Option<&str>) -> Conn {
        // A lazy channel never connects, so no server is needed to build requests.
        let channel = tonic::transport::Endpoint::from_static("http://127.0.0.1:1").connect_lazy();
        Conn { channel, token: token.map(str::to_owned), json: false }
    }

    #[tokio::test]
    async fn the_token_travels_as_a_bearer_authorization_header() {
        let request = conn(Some("s3cret")).request(()).unwrap();
        assert_eq!(request.metadata().get("authorization").unwrap(), "Bearer s3cret");
        let request = conn(None).request(()).unwrap();
        assert!(request.metadata().get("authorization").is_none());
    }

    #[tokio::test]
    async fn a_token_that_cannot_be_a_header_is_refused() {
        let err = conn(Some("line\nbreak")).request(()).unwrap_err();
        assert!(err.to_string().contains("--token"), "{err}");
    }
}
