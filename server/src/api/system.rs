//! `ciql.v1.System`: what this ciqld is (versions, devices, schema).
use std::sync::Arc;

use ciql_proto::v1::{GetInfoRequest, ServerInfo, system_server::System};
use tonic::{Request, Response, Status};

use super::Context;

#[derive(Debug)]
pub struct SystemApi {
    ctx: Arc<Context>,
}

impl SystemApi {
    pub fn new(ctx: Arc<Context>) -> Self {
        Self { ctx }
    }
}

#[tonic::async_trait]
impl System for SystemApi {
    async fn get_info(&self, _: Request<GetInfoRequest>) -> Result<Response<ServerInfo>, Status> {
        let schema_version = self.ctx.store.schema_version().await?;
        let mut devices = vec!["cpu".to_owned()];
        if tch::Cuda::is_available() {
            devices.push("cuda".to_owned());
        }
        Ok(Response::new(ServerInfo {
            version: crate::VERSION.to_owned(),
            libtorch_version: crate::LIBTORCH_VERSION.to_owned(),
            mujoco_version: mujoco_rs::mujoco_version().to_owned(),
            devices,
            schema_version,
            uptime_s: self.ctx.started.elapsed().as_secs_f64(),
        }))
    }
}
