//! health, info.
use std::process::ExitCode;

use ciql_proto::v1::{GetInfoRequest, system_client::SystemClient};
use tonic_health::pb::{
    HealthCheckRequest, health_check_response::ServingStatus, health_client::HealthClient,
};

use crate::Conn;

pub async fn health(conn: &Conn, service: String) -> anyhow::Result<ExitCode> {
    let mut client = HealthClient::new(conn.channel.clone());
    let status =
        client.check(HealthCheckRequest { service: service.clone() }).await?.into_inner().status();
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
